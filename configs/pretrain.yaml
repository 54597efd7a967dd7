# python -m experiments.pretrain [model=tiny|small|paper] [+ablation=no_action] [key=value ...]
# Schema: exumi_jax/training/config.py::PretrainConfig (unknown keys are errors).
defaults:
  - pretrain_schema
  - data: synthetic
  - model: small
  - trainer: default
  - override hydra/job_logging: stdout
  - _self_

run_dir: runs/pretrain_${model.name}_${ablation.name}
wandb: offline      # offline | online | disabled
distributed: false
pipeline:
  tactile_stride: 3
  action_stride: 1
  pixel_threshold: 10.0
  share_threshold: 0.01

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
