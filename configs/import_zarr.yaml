# python -m experiments.import_zarr src=SRC.zarr[.zip] out=dataset.zarr [format=umi]
# Schema: experiments/import_zarr.py::ImportZarrConfig (unknown keys are errors).
defaults:
  - import_zarr_schema
  - common/entry_point
  - _self_
