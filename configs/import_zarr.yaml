# python -m experiments.import_zarr src=SRC.zarr[.zip] out=dataset.zarr [format=umi]
# Schema: experiments/import_zarr.py::ImportZarrConfig (unknown keys are errors).
defaults:
  - import_zarr_schema
  - override hydra/job_logging: stdout
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
