# Paper-resolution synthetic play data (224 x 224 tactile after combining both pads).
path: ""
cache_dir: ""
synthetic:
  episodes: 200
  seed: 0
  mode: play
  resolution: 224
  rgb_resolution: 224
  fps: 30.0
  episode_seconds: 10.0
