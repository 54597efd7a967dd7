# python -m experiments.process_session session=DIR out=dataset.zarr
# Schema: experiments/process_session.py::ProcessSessionConfig (unknown keys are errors).
defaults:
  - process_session_schema
  - common/entry_point
  - _self_
