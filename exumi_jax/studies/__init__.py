"""Studies over the trainers: the ablation sweep and its table, representation probes, the
policy table and the analysis of a run's predictions."""
