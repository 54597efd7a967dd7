# python -m experiments.check_dataset path=DATASET [validate=full]
# Schema: experiments/check_dataset.py::CheckDatasetConfig (unknown keys are errors).
defaults:
  - check_dataset_schema
  - override hydra/job_logging: stdout
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
