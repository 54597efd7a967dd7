# The built-in default: synthetic play data, generated once and cached (data.path empty), at the
# default model's resolution (model=tiny: 32 px; give data.synthetic.resolution=64 with
# model=small, 224 with model=paper, or data=paper).
# Schema: exumi_jax/sim/default_dataset.py::DataConfig.
path: ""
cache_dir: ""
synthetic:
  episodes: 48
  seed: 0
  mode: play
  resolution: 32
  rgb_resolution: 0
  fps: 30.0
  episode_seconds: 8.0
