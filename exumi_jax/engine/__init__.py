"""The training engine: one loop, jitted steps, train state, checkpoints, the run directory
(lock, resume check, metrics file), metrics logging and multi-host helpers. It imports no job:
a trainer hands it a :class:`~exumi_jax.engine.loop.Job`."""
