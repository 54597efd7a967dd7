# python -m experiments.check_dataset path=DATASET [validate=full]
# Schema: experiments/check_dataset.py::CheckDatasetConfig (unknown keys are errors).
defaults:
  - check_dataset_schema
  - common/entry_point
  - _self_
