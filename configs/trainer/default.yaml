# Bound to the trainer schema by the pretraining issue.
seed: 0
max_steps: 2000
batch_size: 16
eval_every: 500
checkpoint_every: 500
lr: 3.0e-4
warmup_steps: 100
weight_decay: 0.05
grad_clip: 1.0
ema_decay: 0.999
