# python -m experiments.eval_policy task=T policy=expert|expert_blind|random|RUN_DIR [episodes=50] [out=DIR]
# Schema: experiments/eval_policy.py::EvalPolicyConfig (unknown keys are errors); env.* is
# exumi_jax/sim/tasks/base.py::TaskConfig (tactile_resolution, rgb_resolution, control_hz, ...).
defaults:
  - eval_policy_schema
  - common/entry_point
  - _self_
