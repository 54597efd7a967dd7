# python -m experiments.policy_table out=DIR [tasks=[...]] [tactile=[none,direct,byol,tpp]]
#   [demos=[150,30]] [episodes=50] [trainer.max_steps=N] [pretrain_trainer.max_steps=N]
# Schema: exumi_jax/studies/policy_table.py::PolicyTableConfig (unknown keys are errors).
# pretrain_data / model / pretrain_trainer: the TPP and BYOL pretraining on play data (the groups of
# experiments.pretrain; model.resolution must equal env.tactile_resolution). policy / trainer:
# every policy (exumi_jax/policy/config.py); policy_data: their episode split and
# width_change_weight (exumi_jax/data/policy_samples.py), task_policy_data.<task>: the fields
# that differ for one task. Evaluation seeds from 1,000,000 (never a demonstration's).
# Finished runs and evals are reused; interrupted runs resume.
defaults:
  - policy_table_schema
  - data@pretrain_data: synthetic
  - model: tiny
  - trainer@pretrain_trainer: default
  - common/entry_point
  - _self_

pretrain_trainer:
  max_steps: 1000

# the drawer's squeeze when the knob slips is a step or two per demonstration: drawn 10x as
# often (docs/policy.md); the other tasks draw every step equally
task_policy_data:
  pull_drawer: {width_change_weight: 10}
