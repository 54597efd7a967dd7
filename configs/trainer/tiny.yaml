# A smoke test: 20 steps of batch 4, one validation batch per eval. Only what differs from the
# schema (exumi_jax/engine/config.py::TrainerConfig) is here.
max_steps: 20
batch_size: 4
eval_every: 10
checkpoint_every: 10
log_every: 5
warmup_steps: 2
weight_decay: 0.0
ema_decay: 0.9
eval_batches: 1  # one batch (0 = the whole fixed validation set)
eval_sample_steps: 4
