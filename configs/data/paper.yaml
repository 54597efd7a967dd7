# Paper-resolution synthetic play data (224 x 224 tactile after combining both pads). Only what
# differs from the schema (sim/default_dataset.py::DataConfig, sim/synthetic.py::SyntheticConfig).
synthetic:
  episodes: 200
  rgb_resolution: 224
  episode_seconds: 10.0
