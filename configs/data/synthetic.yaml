# The built-in default: synthetic play data, generated once and cached (data.path empty).
# Schema: exumi_jax/data/default_dataset.py::DataConfig.
path: ""
cache_dir: ""
synthetic:
  episodes: 48
  seed: 0
  mode: play
  resolution: 64
  rgb_resolution: 0
  fps: 30.0
  episode_seconds: 8.0
