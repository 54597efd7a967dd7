# python -m experiments.calibrate_latency video=SWEEP.mp4 poses=POSES.npz out=latency.json
# Schema: experiments/calibrate_latency.py::CalibrateLatencyConfig (unknown keys are errors).
defaults:
  - calibrate_latency_schema
  - override hydra/job_logging: stdout
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
