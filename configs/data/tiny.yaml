# A few short low-resolution episodes for CPU tests (seconds to generate). Only what differs
# from the schema (sim/default_dataset.py::DataConfig, sim/synthetic.py::SyntheticConfig).
synthetic:
  episodes: 6
  resolution: 32
  episode_seconds: 3.0
