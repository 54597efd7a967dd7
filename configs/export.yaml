# python -m experiments.export checkpoint=RUN_DIR out=DIR [what=policy|tactile_encoder] [step=N]
# Schema: experiments/export.py::ExportConfig (unknown keys are errors).
defaults:
  - export_schema
  - common/entry_point
  - _self_
