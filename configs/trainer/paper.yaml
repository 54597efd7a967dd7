# For model=paper (python -m experiments.pretrain model=paper trainer=paper). Only what differs
# from the schema (exumi_jax/engine/config.py::TrainerConfig) is here.
# Adam's first moment in bfloat16: 2 bytes less per parameter (benchmarks/train_step.py --model
# paper reads this file). The update uses the moment as stored (engine/state.py::
# scale_by_adam_stored_mu); its effect on learning, measured at model=tiny, is within the
# spread between seeds (docs/results/adam_mu_dtype.md).
adam_mu_dtype: bfloat16
