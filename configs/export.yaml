# python -m experiments.export checkpoint=RUN_DIR out=DIR [what=policy|tactile_encoder] [step=N]
# Schema: experiments/export.py::ExportConfig (unknown keys are errors).
defaults:
  - export_schema
  - override hydra/job_logging: stdout
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
