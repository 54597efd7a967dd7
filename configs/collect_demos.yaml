# python -m experiments.collect_demos task=pull_drawer|peg_in_hole|put_ball|open_bottle [episodes=150] [out=P]
# Schema: experiments/collect_demos.py::CollectDemosConfig (unknown keys are errors); env.* is
# exumi_jax/sim/tasks/base.py::TaskConfig (tactile_resolution, rgb_resolution, control_hz, ...).
defaults:
  - collect_demos_schema
  - common/entry_point
  - _self_
