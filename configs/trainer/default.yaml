# Every value comes from the schema,
# exumi_jax/engine/config.py::TrainerConfig (1,000 steps of batch 16 at lr 1e-3, warmup 50,
# eval every 500, checkpoint every 250, EMA 0.995, the whole fixed validation set per eval).
# Override any key on the command line, e.g. trainer.max_steps=5000 trainer.batch_size=32.
