seed: 0
max_steps: 20
batch_size: 4
eval_every: 10
checkpoint_every: 10
log_every: 5
lr: 1.0e-3
warmup_steps: 2
weight_decay: 0.0
grad_clip: 1.0
ema_decay: 0.9
train_vae: true
compute_dtype: float32
num_workers: 0
eval_batches: 1  # a smoke test: one batch (0 = the whole fixed validation set)
eval_sample_steps: 4
