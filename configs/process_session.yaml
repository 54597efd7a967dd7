# python -m experiments.process_session session=DIR out=dataset.zarr
# Schema: experiments/process_session.py::ProcessSessionConfig (unknown keys are errors).
defaults:
  - process_session_schema
  - override hydra/job_logging: stdout
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
