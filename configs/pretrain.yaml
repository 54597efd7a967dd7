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
# Re-running into the same run_dir resumes from its newest checkpoint that restores (a corrupt
# one is reported and moved to run_dir/checkpoints_corrupt/). The saved config must fit: a
# different model.* or ablation.* is always refused; different data.*, pipeline.*, dataset,
# trainer.seed or trainer.batch_size only with resume=force; other trainer.* changes are noted.
# One run at a time: run_dir/.lock (a stale one from a dead process on this host is taken over).
resume: auto        # auto | force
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
