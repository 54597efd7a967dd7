# Schema: exumi_jax/training/config.py::TrainerConfig
seed: 0
max_steps: 1000
batch_size: 16
eval_every: 500
checkpoint_every: 250
log_every: 10
lr: 1.0e-3
warmup_steps: 50
weight_decay: 0.05
grad_clip: 1.0
ema_decay: 0.995
train_vae: true
compute_dtype: float32
adam_mu_dtype: float32  # bfloat16: Adam's first moment in bf16, 2 bytes/parameter less
num_workers: 0
eval_batches: 0  # 0 = the whole fixed validation set (256 chunks = 32 batches of 8 by default)
eval_sample_steps: 10
