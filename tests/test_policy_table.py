"""The policy-table launcher: the arms' settings reach every policy's PolicyTrainConfig, the
per-episode outcomes pair every arm and seed on the same episodes, the table carries the paired
statistics, and a rerun redoes nothing (training and evaluation stood in for); then once end to
end at toy sizes."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import pytest
from helpers import TINY_MODEL

from exumi_jax.cli import ConfigError, to_dataclass
from exumi_jax.sim.synthetic import SyntheticConfig, generate_dataset
from exumi_jax.studies import policy_table as tab
from exumi_jax.studies.policy_table import ARMS, PolicyTableConfig, run_table
from exumi_jax.studies.policy_table_report import OUTCOME_FIELDS, read_outcomes

TINY_POLICY = {
    "vit": {"patch_size": 8, "width": 16, "depth": 1, "heads": 2, "keypoints": 4},
    "width": 16, "depth": 1, "heads": 2, "train_steps": 10, "sample_steps": 2,
    "direct": {"channels": [4, 8], "feature_dim": 8},
    "tactile": {"width": 8, "dim": 8, "keypoints": 2},
}  # fmt: skip
STEPS = {"warmup_steps": 1, "eval_batches": 1, "log_every": 1, "checkpoint_every": 2}
BASE = {"model": TINY_MODEL, "env": {"tactile_resolution": 16, "rgb_resolution": 16},
        "policy": TINY_POLICY, "progress": False}  # fmt: skip


def _result(episodes: int, seed: int, success) -> dict:
    outs = [{"seed": seed + i, "success": bool(success(i)), "final": {}} for i in range(episodes)]
    k = sum(o["success"] for o in outs)
    return {"outcomes": outs, "success_rate": k / episodes, "successes": k,
            "episodes": episodes, "seed": seed, "wilson95": [0.0, 1.0]}  # fmt: skip


def _stand_ins(monkeypatch, trained: dict) -> None:
    """Pretraining, demonstrations, policy training and evaluation stood in for: a policy of
    arm ``vision`` succeeds on the first episode only, ``tpp_vae`` on every one, the others on
    the first ``seed + 1``; the expert on all, the blind one on every other, random on none."""
    monkeypatch.setattr(tab, "_pretrain", lambda cfg: {"tpp": "PRE/tpp", "byol": "PRE/byol"})
    monkeypatch.setattr(
        tab, "collect_demos", lambda task, out, *a, **k: Path(out).mkdir(parents=True)
    )

    def train(pcfg, progress):
        trained[Path(pcfg.run_dir).name] = pcfg
        Path(pcfg.run_dir).mkdir(parents=True, exist_ok=True)
        (Path(pcfg.run_dir) / "step").write_text(str(pcfg.trainer.max_steps))

    def step(run_dir):
        f = Path(run_dir) / "step"
        return int(f.read_text()) if f.is_file() else None

    def evaluate_policy(run_dir, task, cfg, ev_dir, label):
        arm, seed = re.fullmatch(r".+_d\d+_(.+)_s(\d+)", label).groups()
        rule = {"vision": lambda i: i == 0, "tpp_vae": lambda i: True}.get(
            arm, lambda i: i < int(seed) + 1)  # fmt: skip
        return _result(cfg.episodes, cfg.eval_seed, rule)

    def scripted(env, ctrl, episodes, seed, out, **k):
        rule = {"expert": lambda i: True, "expert_blind": lambda i: i % 2 == 0}
        return _result(episodes, seed, rule.get(k["label"], lambda i: False))

    monkeypatch.setattr(tab, "_train_policy", train)
    monkeypatch.setattr(tab, "_policy_step", step)
    monkeypatch.setattr(tab, "_evaluate_policy", evaluate_policy)
    monkeypatch.setattr(tab, "evaluate", scripted)


def test_every_arm_and_seed_is_trained_as_its_arm_says_and_paired_on_the_same_episodes(
    tmp_path, monkeypatch
):
    trained: dict = {}
    _stand_ins(monkeypatch, trained)
    cfg = to_dataclass(
        {**BASE, "out": str(tmp_path / "t"), "arms": list(ARMS), "demos": [4], "seeds": [0, 1],
         "episodes": 4, "trainer": {"max_steps": 2}},
        PolicyTableConfig,
    )  # fmt: skip
    assert cfg.tasks == ["pull_drawer", "peg_in_hole"] and cfg.readout == "keypoints"
    rows = run_table(cfg)

    # one policy per (task, demos, arm, seed), each with its arm's settings
    assert len(trained) == 2 * len(ARMS) * 2
    for name, p in trained.items():
        arm, seed = name.split("_d4_")[1].rsplit("_s", 1)
        t = p.policy.tactile
        assert p.trainer.seed == int(seed) and p.max_demos == 4 and p.run_dir.endswith(name)
        assert p.tactile == ARMS[arm].tactile
        assert p.encoder_random_init == (arm == "random_tpp")
        assert p.encoder_checkpoint == {"tpp": "PRE/tpp", "byol": "PRE/byol"}.get(p.tactile, "")
        assert p.policy.direct.keypoints == (16 if arm == "direct" else 0)
        want = {"byol": ("feature_map", "keypoints"), "tpp_tokens": ("fusion_tokens", "keypoints"),
                "tpp_vae": ("vae_latent", "keypoints"), "random_tpp": ("vae_latent", "keypoints"),
                "tpp_pooled": ("pooled", "mean")}.get(arm, ("", "keypoints"))  # fmt: skip
        assert (t.features, t.readout) == want and t.mode == "none" and not t.shape
    assert {n for n in trained if n.startswith("peg_in_hole")} == {
        f"peg_in_hole_d4_{a}_s{s}" for a in ARMS for s in (0, 1)}  # fmt: skip

    # outcomes.csv: one row per episode, every arm and seed on the same episode seeds
    out = tmp_path / "t"
    with open(out / "outcomes.csv") as f:
        assert next(csv.reader(f)) == OUTCOME_FIELDS
    outcomes = read_outcomes(out / "outcomes.csv")
    assert len(outcomes) == 2 * (3 + len(ARMS) * 2) * 4
    eps = set(range(cfg.eval_seed, cfg.eval_seed + 4))
    runs: dict = {}
    for o in outcomes:
        runs.setdefault((o["task"], o["demos"], o["arm"], o["seed"]), set()).add(o["episode_seed"])
    assert all(v == eps for v in runs.values())
    assert {k for k in runs if k[2] in ("expert", "expert_blind", "random")} == {
        (t, 0, a, -1) for t in cfg.tasks for a in ("expert", "expert_blind", "random")}  # fmt: skip
    # the hidden condition of an episode seed is the task's, the same in every row
    cond = {(o["task"], o["episode_seed"]): o["condition"] for o in outcomes}
    assert len(cond) == 8 and all(
        o["condition"] == cond[(o["task"], o["episode_seed"])] for o in outcomes)  # fmt: skip
    assert {c for (t, _), c in cond.items() if t == "pull_drawer"} <= {"heavy", "light"}
    assert {c for (t, _), c in cond.items() if t == "peg_in_hole"} <= {"within_chamfer",
                                                                        "off_chamfer"}  # fmt: skip
    env = tab.make_task("pull_drawer", cfg.env)
    assert tab.episode_conditions("pull_drawer", env, [cfg.eval_seed]) == {
        cfg.eval_seed: cond[("pull_drawer", cfg.eval_seed)]}  # fmt: skip

    # the paired statistics: tpp_vae wins 3 of 4 episodes of each seed over vision, loses none
    r = next(x for x in rows if x["task"] == "peg_in_hole" and x["arm"] == "tpp_vae")
    assert r["vs_vision_diff_pts"] == 75.0 and (r["vs_vision_a_only"], r["vs_vision_b_only"]) == (
        6,
        0,
    )
    assert r["vs_vision_mcnemar_p"] == pytest.approx(2 * 0.5**6)
    assert r["vs_vision_bootstrap_p"] < 0.05 and r["vs_vision_lo_pts"] < 75 < r["vs_vision_hi_pts"]
    # the pretrained arms against their controls: random_tpp wins 1 and 2 of 4 (seeds 0, 1)
    assert (r["vs_random_tpp_a_only"], r["vs_random_tpp_b_only"]) == (3 + 2, 0)
    assert r["vs_byol_diff_pts"] == 62.5 and "vs_random_tpp_diff_pts" not in rows[3 + 0]
    d = next(x for x in rows if x["task"] == "peg_in_hole" and x["arm"] == "direct")
    assert (d["success_mean"], d["seed_rates"]) == (0.375, "0.250 0.500")
    assert d["success_std"] == pytest.approx(0.125 * 2**0.5) and "vs_direct_mcnemar_p" not in d
    with open(out / "results.csv") as f:
        got = list(csv.DictReader(f))
    assert len(got) == len(rows) == 2 * (3 + len(ARMS))
    assert {"success_heavy", "success_within_chamfer", "vs_direct_bootstrap_p"} <= set(got[0])
    table = (out / "table.md").read_text()
    for words in ("**Commit:**", "**Machine:**", "**Command:**", "McNemar p", "bootstrap p",
                  "### `pull_drawer`, 4 demonstrations",
                  "| frozen TPP, VAE latent | 100.0 ± 0.0 %",
                  "| +75.0 [", "| 0.0312 |", "random-init TPP (control)", "heavy (",
                  "Against the controls", "| frozen arm | vs random_tpp [95 %]"):  # fmt: skip
        assert words in table, words

    # a rerun trains and evaluates nothing again
    def refuse(*a, **k):
        raise AssertionError("redid finished work")

    for name in ("_train_policy", "_evaluate_policy", "evaluate"):
        monkeypatch.setattr(tab, name, refuse)
    assert run_table(cfg) == rows


def test_a_ledger_carries_the_table_across_sittings_with_their_own_out(tmp_path, monkeypatch):
    trained: dict = {}
    _stand_ins(monkeypatch, trained)
    ledger = tmp_path / "docs" / "outcomes.csv"
    base = {**BASE, "tasks": ["peg_in_hole"], "arms": ["vision", "tpp_vae"], "demos": [4],
            "episodes": 3, "trainer": {"max_steps": 2}, "ledger": str(ledger)}  # fmt: skip
    first = to_dataclass({**base, "out": str(tmp_path / "a"), "seeds": [0]}, PolicyTableConfig)
    run_table(first)
    assert sorted(trained) == ["peg_in_hole_d4_tpp_vae_s0", "peg_in_hole_d4_vision_s0"]
    with open(ledger) as f:
        assert next(csv.reader(f)) == [*OUTCOME_FIELDS, "train_s", "commit", "world"]
    assert len(read_outcomes(ledger)) == (3 + 2) * 3
    assert all(re.fullmatch(r"[0-9a-f]+(\+changes)?|unknown", r["commit"])
               for r in read_outcomes(ledger))  # fmt: skip
    assert not [p for p in ledger.parent.iterdir() if p.name != "outcomes.csv"]  # staged write

    # another sitting in another out: seed 0 comes from the ledger, only seed 1 trains
    trained.clear()
    second = to_dataclass({**base, "out": str(tmp_path / "b"), "seeds": [0, 1]}, PolicyTableConfig)
    rows = run_table(second)
    assert sorted(trained) == ["peg_in_hole_d4_tpp_vae_s1", "peg_in_hole_d4_vision_s1"]
    assert len(read_outcomes(ledger)) == (3 + 2 * 2) * 3
    r = next(x for x in rows if x["arm"] == "tpp_vae")
    assert r["seeds"] == "0 1" and r["vs_vision_a_only"] == 2 * 2
    assert "outcomes from `" in (tmp_path / "b" / "table.md").read_text()
    assert read_outcomes(tmp_path / "b" / "outcomes.csv") == [
        {k: o[k] for k in OUTCOME_FIELDS} for o in read_outcomes(ledger)]  # fmt: skip

    # a sitting on other episodes would break the pairing: refused, naming the cell
    other = to_dataclass({**base, "out": str(tmp_path / "c"), "seeds": [0], "episodes": 4},
                         PolicyTableConfig)  # fmt: skip
    with pytest.raises(
        ValueError, match=r"cell \('peg_in_hole', 4, 'vision', 0\) holds episode seeds"
    ):
        run_table(other)

    # a ledger of another world's tasks (rows from before the world column: the hand-written
    # one's) is refused before anything trains, never paired with this world's outcomes
    earlier = tmp_path / "earlier.csv"
    with open(ledger) as f, open(earlier, "w", newline="") as g:
        rows = list(csv.DictReader(f))
        w = csv.DictWriter(g, fieldnames=[k for k in rows[0] if k != "world"])
        w.writeheader()
        w.writerows({k: v for k, v in r.items() if k != "world"} for r in rows)
    trained.clear()
    old = to_dataclass({**base, "out": str(tmp_path / "d"), "seeds": [0], "ledger": str(earlier)},
                       PolicyTableConfig)  # fmt: skip
    with pytest.raises(ValueError, match="holds outcomes of the hand-written world"):
        run_table(old)
    assert not trained


def test_the_table_refuses_an_unknown_arm_naming_the_known_ones():
    base = {"out": "x", "model": {"resolution": 32}}
    with pytest.raises(ConfigError, match=r"unknown arms \['tpp_big'\]: the arms are \['vision'"):
        to_dataclass({**base, "arms": ["vision", "tpp_big"]}, PolicyTableConfig)
    for bad, words in (({"readout": "max"}, "readout must be one of"),
                       ({"random_features": "feature_map"}, "random_features must be one of"),
                       ({"seeds": [0, 0]}, "must not repeat")):  # fmt: skip
        with pytest.raises(ConfigError, match=words):
            to_dataclass({**base, **bad}, PolicyTableConfig)
    cfg = to_dataclass({**base, "random_features": "pooled", "readout": "attention"},
                       PolicyTableConfig)  # fmt: skip
    p = tab.policy_config(cfg, "peg_in_hole", 5, "random_tpp", 2, {"tpp": "R"}, "d", "r")
    assert (p.policy.tactile.features, p.policy.tactile.readout) == ("pooled", "mean")
    p = tab.policy_config(cfg, "peg_in_hole", 5, "byol", 2, {"byol": "B"}, "d", "r")
    assert (p.policy.tactile.readout, p.encoder_checkpoint, p.trainer.seed) == ("attention", "B", 2)


def test_fusion_features_of_untrained_null_embeddings_are_refused_before_any_policy(monkeypatch):
    import exumi_jax.policy.trainer  # noqa: F401  (first, so that it binds the real load_run)
    import exumi_jax.pretraining.model as pm

    class Untrained:  # a TPP pretrained without condition dropout
        FEATURES = ("vae_latent", "fusion_tokens", "pooled")

        def untrained_conditions(self):
            return ("null_action",)

    monkeypatch.setattr(pm, "load_run", lambda run_dir: (Untrained(), None, None))
    base = {"out": "x", "model": {"resolution": 32}}
    encoders = {"tpp": "R", "byol": "B"}
    for arms in (["vision", "tpp_vae"], ["random_tpp"]):
        cfg = to_dataclass({**base, "arms": arms, "random_features": "fusion_tokens"},
                           PolicyTableConfig)  # fmt: skip
        tab._check_features(cfg, encoders)  # the VAE latent, or a random init: nothing untrained
    cfg = to_dataclass({**base, "arms": ["vision", "tpp_tokens"]}, PolicyTableConfig)
    with pytest.raises(
        ValueError, match="R: policy.tactile.features=fusion_tokens reads null_action"
    ):
        tab._check_features(cfg, encoders)


def test_task_policy_data_overrides_one_task_and_rejects_what_it_does_not_know():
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


def test_the_table_runs_end_to_end_once_at_toy_sizes(tmp_path, monkeypatch):
    play = tmp_path / "play.zarr"
    generate_dataset(play, SyntheticConfig(episodes=4, seed=2, resolution=16,
                                           episode_seconds=2.0), progress=False)  # fmt: skip
    cfg = to_dataclass(
        {**BASE, "out": str(tmp_path / "t"), "tasks": ["peg_in_hole"],
         "arms": ["tpp_tokens", "random_tpp"], "demos": [4], "seeds": [0], "episodes": 2,
         "pretrain_data": {"path": str(play)},
         "pretrain_trainer": {"max_steps": 2, "batch_size": 4, "eval_every": 2, **STEPS},
         "trainer": {"max_steps": 2, "batch_size": 4, "eval_every": 2, **STEPS}},
        PolicyTableConfig,
    )  # fmt: skip
    rows = run_table(cfg)
    assert [r["arm"] for r in rows] == ["expert", "expert_blind", "random", "tpp_tokens",
                                        "random_tpp"]  # fmt: skip
    assert rows[0]["success_mean"] == 1.0 and rows[0]["evaluated"] == 2
    run = tmp_path / "t" / "runs" / "peg_in_hole_d4_random_tpp_s0"
    meta = json.loads((tmp_path / "t" / "evals" / run.name / "eval.json").read_text())
    assert meta["policy_step"] == 2 and meta["episodes"] == 2
    from exumi_jax.policy.trainer import load_policy

    loaded = load_policy(run)
    assert loaded.config["encoder_random_init"] is True
    assert loaded.config["policy"]["tactile"]["features"] == "vae_latent"
    tokens = load_policy(run.with_name("peg_in_hole_d4_tpp_tokens_s0")).config["policy"]["tactile"]
    assert (tokens["features"], tokens["readout"]) == ("fusion_tokens", "keypoints")
    assert "| random-init TPP (control) |" in (tmp_path / "t" / "table.md").read_text()

    # a rerun trains and evaluates nothing again
    import exumi_jax.policy.trainer as pt

    def refuse(*a, **k):
        raise AssertionError("redid finished work")

    monkeypatch.setattr(pt, "run", refuse)
    monkeypatch.setattr(tab, "evaluate", refuse)
    assert [r["success_mean"] for r in run_table(cfg)] == [r["success_mean"] for r in rows]


def test_every_task_names_its_hidden_condition_and_the_peg_splits_where_a_blind_aim_fails():
    # the peg goes in by eye when its offset is within the chamfer and the hole's play
    peg = tab.CONDITIONS["peg_in_hole"]
    assert tab.PEG_WITHIN == pytest.approx(0.0045)
    assert [peg({"offset_m": x}) for x in (0.0, -0.0045, 0.0046, -0.008)] == [
        "within_chamfer", "within_chamfer", "off_chamfer", "off_chamfer"]  # fmt: skip
    assert set(tab.CONDITIONS) == set(tab.TASKS)
    for task in ("put_ball", "open_bottle"):
        env = tab.make_task(task, tab.TaskConfig())
        got = tab.episode_conditions(task, env, range(6))
        assert set(got.values()) <= set(type(env).conditions), got
        for name, hidden in type(env).conditions.items():
            env.reset(0, **hidden)
            assert tab.CONDITIONS[task](env.privileged()) == name
