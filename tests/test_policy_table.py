"""The policy-table launcher end to end at toy sizes: pretraining once, demonstrations, the
policies, evaluations, the table; a rerun redoes nothing."""

from __future__ import annotations

import csv

from helpers import TINY_MODEL

from exumi_jax.cli import to_dataclass
from exumi_jax.sim.synthetic import SyntheticConfig, generate_dataset
from exumi_jax.studies.policy_table import PolicyTableConfig, run_table

TINY_POLICY = {
    "vit": {"patch_size": 8, "width": 16, "depth": 1, "heads": 2, "keypoints": 4},
    "width": 16, "depth": 1, "heads": 2, "train_steps": 10, "sample_steps": 2,
    "direct": {"channels": [4, 8], "feature_dim": 8},
}  # fmt: skip
STEPS = {"warmup_steps": 1, "eval_batches": 1, "log_every": 1, "checkpoint_every": 2}


def test_policy_table_runs_once_and_writes_the_table(tmp_path, monkeypatch):
    play = tmp_path / "play.zarr"
    generate_dataset(play, SyntheticConfig(episodes=4, seed=2, resolution=16,
                                           episode_seconds=2.0), progress=False)  # fmt: skip
    cfg = to_dataclass(
        {
            "out": str(tmp_path / "table"), "tasks": ["peg_in_hole"], "tactile": ["byol", "tpp"],
            "demos": [4], "episodes": 2, "pretrain_data": {"path": str(play)}, "model": TINY_MODEL,
            "pretrain_trainer": {"max_steps": 2, "batch_size": 4, "eval_every": 2, **STEPS},
            "env": {"tactile_resolution": 16, "rgb_resolution": 16},
            "policy": TINY_POLICY,
            "trainer": {"max_steps": 2, "batch_size": 4, "eval_every": 2, **STEPS},
            "progress": False,
        },
        PolicyTableConfig,
    )  # fmt: skip
    rows = run_table(cfg)
    got = {(r["policy"], r["demos"]) for r in rows}
    assert got == {("expert", 0), ("expert_blind", 0), ("random", 0), ("byol", 4), ("tpp", 4)}
    expert = next(r for r in rows if r["policy"] == "expert")
    assert expert["success_rate"] == 1.0 and expert["episodes"] == 2
    for r in rows:
        assert 0.0 <= r["wilson_lo"] <= r["success_rate"] <= r["wilson_hi"] <= 1.0
    table = (tmp_path / "table" / "table.md").read_text()
    assert "vision + touch (BYOL, frozen)" in table and "random floor" in table
    assert "per hidden condition" not in table  # peg_in_hole's hidden offset is a number
    with open(tmp_path / "table" / "results.csv") as f:
        assert len(list(csv.DictReader(f))) == len(rows)

    # a rerun trains and evaluates nothing again
    import exumi_jax.policy.trainer as pt

    def refuse(*a, **k):
        raise AssertionError("retrained a finished policy")

    monkeypatch.setattr(pt, "run", refuse)
    import exumi_jax.studies.policy_table as tab

    monkeypatch.setattr(tab, "evaluate", refuse)
    again = run_table(cfg)
    assert [r["success_rate"] for r in again] == [r["success_rate"] for r in rows]


def test_successes_are_split_by_a_categorical_hidden_condition(tmp_path):
    from exumi_jax.studies.policy_table import _row, by_condition, write_table

    def result(pairs):
        outs = [{"success": s, "final": {"load": load, "opened_m": 0.01}} for load, s in pairs]
        k = sum(s for _, s in pairs)
        return {"outcomes": outs, "success_rate": k / len(pairs), "successes": k,
                "episodes": len(pairs), "seed": 1, "wilson95": [0.0, 1.0]}  # fmt: skip

    r = result([("heavy", True), ("light", True), ("heavy", False), ("light", True)])
    assert by_condition(r) == "load=heavy 1/2; load=light 2/2"
    assert by_condition({"outcomes": [{"success": True, "final": {"offset_m": 0.002}}]}) == ""
    rows = [_row("pull_drawer", 5, "direct", r, 1.0, None),
            _row("pull_drawer", 0, "expert", result([("heavy", True)]), 0.0, None)]  # fmt: skip
    md = write_table(rows, tmp_path)
    assert "| vision + touch (direct) | 5 | load=heavy 1/2; load=light 2/2 |" in md
    assert "| scripted expert (privileged) | - | load=heavy 1/1 |" in md


def test_task_policy_data_overrides_one_task_and_rejects_what_it_does_not_know():
    import pytest

    from exumi_jax.cli import ConfigError

    base = {"out": "x", "model": {"resolution": 32}}
    cfg = to_dataclass(
        {**base, "task_policy_data": {"pull_drawer": {"width_change_weight": 10}}},
        PolicyTableConfig,
    )
    assert cfg.data_for("pull_drawer").width_change_weight == 10
    assert cfg.data_for("put_ball") == cfg.policy_data  # the others keep policy_data
    for bad, words in (
        ({"pull_drawer": {"width_change_wait": 10}}, "width_change_wait"),
        ({"drawer": {}}, "unknown task 'drawer'"),
        ({"pull_drawer": {"width_change_weight": 0.5}}, "must be >= 1"),
    ):
        with pytest.raises(ConfigError, match=words):
            to_dataclass({**base, "task_policy_data": bad}, PolicyTableConfig)
