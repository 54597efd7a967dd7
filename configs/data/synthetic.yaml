# The built-in default: synthetic play data, generated once and cached (data.path empty), at the
# default model's resolution (model=tiny: 32 px; give data.synthetic.resolution=64 with
# model=small, 224 with model=paper, or data=paper). Only what differs from the schema
# (exumi_jax/sim/default_dataset.py::DataConfig, sim/synthetic.py::SyntheticConfig) is here.
synthetic:
  episodes: 48
  resolution: 32
