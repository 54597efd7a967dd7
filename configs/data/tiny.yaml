# A few short low-resolution episodes for CPU tests (seconds to generate).
path: ""
cache_dir: ""
synthetic:
  episodes: 6
  seed: 0
  mode: play
  resolution: 32
  rgb_resolution: 0
  fps: 30.0
  episode_seconds: 3.0
