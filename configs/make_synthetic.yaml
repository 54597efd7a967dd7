# python -m experiments.make_synthetic out=DIR episodes=N seed=S mode=play|task resolution=R
# Schema: experiments/make_synthetic.py::MakeSyntheticConfig (unknown keys are errors).
defaults:
  - make_synthetic_schema
  - common/entry_point
  - _self_

out: data/synthetic_${mode}.zarr
episodes: 8
seed: 0
mode: play            # play: contact-rich (> 60 % active); task: pick-and-place (< 10 %)
resolution: 224       # tactile_combined side, px (paper: 224)
rgb_resolution: 0     # 0 = same as resolution
fps: 30.0
episode_seconds: 8.0
overwrite: false
progress: true
workers: 0            # processes simulating episodes (same bytes for any number); 0 = one per CPU
