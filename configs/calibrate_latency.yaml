# python -m experiments.calibrate_latency video=SWEEP.mp4 poses=POSES.npz out=latency.json
# Schema: experiments/calibrate_latency.py::CalibrateLatencyConfig (unknown keys are errors).
defaults:
  - calibrate_latency_schema
  - common/entry_point
  - _self_
