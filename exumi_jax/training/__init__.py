"""Train state, step functions, sharding, checkpoints and logging."""
