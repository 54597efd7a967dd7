"""The analysis notebooks (``notebooks/``) run end to end on tiny data made here, and are
committed with their outputs stripped. ``pytest -k notebook`` runs these and the TPP
predictions notebook (in ``test_training.py``, on its 6-step run)."""

import json
from pathlib import Path

import nbformat
import numpy as np
import pytest
from helpers import notebook_outputs, run_notebook

from exumi_jax.data.chunks import ChunkConfig, ChunkIndex
from exumi_jax.data.explore import activity_summary, episode_table
from exumi_jax.data.stats import frame_activity
from exumi_jax.data.store import open_dataset
from exumi_jax.studies.sweep_table import read_results, write_results

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def test_notebooks_are_committed_stripped_with_one_parameter_cell():
    paths = sorted(NOTEBOOKS.glob("*.ipynb"))
    assert len(paths) >= 3, paths
    for path in paths:
        nb = nbformat.read(path, as_version=4)
        nbformat.validate(nb)
        code = [c for c in nb.cells if c.cell_type == "code"]
        dirty = [i for i, c in enumerate(code) if c.outputs or c.execution_count is not None]
        assert not dirty, f"{path.name}: code cells {dirty} carry outputs; strip them"
        tagged = [c for c in code if "parameters" in c.metadata.get("tags", [])]
        assert len(tagged) == 1, f"{path.name}: {len(tagged)} parameter cells"


def test_episode_table_and_activity_agree_with_the_store_and_the_pipeline(tiny_dataset):
    ds = open_dataset(tiny_dataset)
    rows = episode_table(ds)
    assert [r["frames"] for r in rows] == ds.episode_lengths.tolist()
    fps = ds.attrs.get("fps", 30.0)
    assert all(abs(r["fps"] - fps) < 0.01 * fps for r in rows), rows
    cfg = ChunkConfig(share_threshold=0.02)
    act = activity_summary(ds, cfg)
    shares = frame_activity(ds, cfg.pixel_threshold)
    active = (shares > cfg.share_threshold).any(axis=1)
    assert act.active_frame_share == pytest.approx(active.mean())
    index = ChunkIndex(ds.episode_lengths, np.arange(ds.num_episodes), active, ds.episode_ends, cfg)
    assert (
        len(act.chunk_shares)
        == len(index)
        == sum(max(0, n - cfg.span + 1) for n in ds.episode_lengths)
    )
    assert act.acceptance_rate == pytest.approx(index.acceptance_rate)
    assert (
        0 < act.active_frame_share < 1
        and 0 <= act.chunk_shares.min() <= act.chunk_shares.max() <= 1
    )


def test_notebook_dataset_explorer(tiny_dataset, tmp_path):
    nb = run_notebook("01_dataset_explorer", {"dataset": str(tiny_dataset), "frames": 3}, tmp_path)
    text, images = notebook_outputs(nb)
    ds = open_dataset(tiny_dataset)
    assert f"{ds.num_episodes} episodes, {ds.num_frames} frames" in text
    assert "tactile channel order: exumi" in text
    act = activity_summary(ds)
    assert f"acceptance rate: {act.acceptance_rate:.1%}" in text
    assert images >= 3 + 1  # the frames shown (3, maybe + the most active) and the histograms


def test_notebook_session_qa(tmp_path):
    from exumi_jax.data.raw.session import ProcessConfig, process_session
    from exumi_jax.sim.synthetic_session import SessionConfig, make_session

    root = tmp_path / "session"
    make_session(root, SessionConfig(tracking_gap_demo=1, short_demo=True))
    report = process_session(root, tmp_path / "ds.zarr", ProcessConfig(progress=False))
    nb = run_notebook("02_session_qa", {"session": str(root)}, tmp_path)
    text, images = notebook_outputs(nb)
    assert f"latency {report['latency_s'] * 1e3:.2f} ms" in text
    assert f"usable: {report['usable_demos']} / {report['total_demos']} demos" in text
    dropped = [d for d in report["demos"] if not d["kept"]]
    assert dropped and all(d["reason"] in text for d in dropped)
    assert images == 2  # the latency fit and the timeline


def test_notebook_ablation_tables(tmp_path):
    rng = np.random.default_rng(3)
    rows = []
    switches = {"full": (1, 1, 1), "no_action": (1, 0, 1), "no_history": (0, 1, 1)}
    for name, (h, a, r) in switches.items():
        for seed in (0, 1):
            row = {"ablation": name, "seed": seed, "use_history": bool(h), "use_action": bool(a),
                   "use_rgb": bool(r), "val_mse": float(rng.uniform(0.005, 0.02)),
                   "val_mse_shuffled_actions": 0.011, "val_mse_sample": 0.012,
                   "val_mse_persistence": 0.0094, "val_mse_mean_frame": 0.04}  # fmt: skip
            row.update({f"val_mse_t{k}": 0.002 * k for k in range(1, 5)})
            row.update({f"pers_t{k}": 0.0025 * k for k in range(1, 5)})
            rows.append({**row, "val_chunks": 256, "steps": 10, "wall_s": 1.0, "run_dir": "x"})
    write_results(rows, tmp_path / "sweep")
    back = read_results(tmp_path / "sweep")
    assert back == [{**r, "run_dir": "x"} for r in rows]  # numbers and booleans parsed back
    (tmp_path / "sweep" / "probe_table.md").write_text(
        "| encoder | contact |\n|---|---|\n| tpp | 0.9 |\n"
    )
    nb = run_notebook("04_ablation_tables", {"sweep": str(tmp_path / "sweep")}, tmp_path)
    text, images = notebook_outputs(nb)
    full = np.mean([r["val_mse"] for r in rows if r["ablation"] == "full"])
    assert f"{full:.5f}" in text and "x persistence" in text and "| tpp | 0.9 |" in text
    assert images == 1
    assert not any("Traceback" in json.dumps(c.get("outputs", [])) for c in nb.cells)
