"""Guards for faults the other tests could not see, and the second reliability round's cases
outside the dataset and artifact code: staged replacement, dead writers' leftovers, read-only
outputs, one error line through a chain of causes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from exumi_jax.cli import error_line
from exumi_jax.data.policy_samples import PolicyDataConfig, PolicySource
from exumi_jax.data.raw.session import SessionError, process_session
from exumi_jax.data.replace import remove_dead_leftovers, staged_output
from exumi_jax.data.store import StoreError
from exumi_jax.models.vae import VAE, VAEConfig
from exumi_jax.sim.synthetic import SyntheticConfig, generate_dataset

TINY = SyntheticConfig(episodes=2, seed=3, resolution=16, episode_seconds=1.0)


def _dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_policy_validation_index_is_exactly_the_validation_episodes(peg_demos):
    src = PolicySource(peg_demos, PolicyDataConfig(val_every=4))
    train, val = (set(src.index[s][:, 0].tolist()) for s in ("train", "val"))
    assert val == set(src.splits["val"]) and train == set(src.splits["train"])
    assert not train & val and len(train | val) == len(src.episodes)
    steps = {s: sum(len(src.episodes[e]["width"]) for e in src.splits[s]) for s in src.splits}
    assert {s: len(src.index[s]) for s in src.splits} == steps  # every step, once


def test_vae_decode_maps_the_decoder_output_to_unit_range():
    vae = VAE(VAEConfig(base_channels=8, channel_mult=[1, 2], latent_channels=2), rngs=nnx.Rngs(0))
    out = vae.decoder.out
    out.kernel[...] = jnp.zeros_like(out.kernel[...])
    out.bias[...] = jnp.array([-1.0, 0.0, 0.6])  # the decoder's output, in [-1, 1]
    img = np.asarray(vae.decode(jnp.ones((2, 4, 4, 2))))
    assert img.shape == (2, 8, 8, 3)
    np.testing.assert_allclose(img, np.broadcast_to([0.0, 0.5, 0.8], img.shape), atol=1e-6)


# ---------------------------------------------------------------------- staged replacement


def test_overwrite_refuses_a_dataset_folder_holding_the_users_files(tmp_path):
    out = tmp_path / "d.zarr"
    generate_dataset(out, TINY, progress=False)
    (out / "notes.txt").write_text("my labels")
    (out / "labels").mkdir()
    with pytest.raises(FileExistsError, match=r"not part of the dataset \(labels, notes.txt\)"):
        generate_dataset(out, TINY, overwrite=True, progress=False)
    assert (out / "notes.txt").read_text() == "my labels" and (out / "data").is_dir()
    (out / "notes.txt").unlink()
    (out / "labels").rmdir()
    generate_dataset(out, TINY, overwrite=True, progress=False)  # nothing of the user's: replaced


def test_the_next_writer_removes_a_dead_writers_partial_and_restores_its_old_copy(tmp_path):
    out = tmp_path / "d.zarr"
    dead, alive = _dead_pid(), os.getppid()
    partial = tmp_path / f".d.zarr.partial-{dead}-ab12"
    other = tmp_path / f".e.zarr.zip.partial-{dead}.zip"
    running = tmp_path / f".d.zarr.partial-{alive}-cd34"
    mine = tmp_path / ".notes.partial-x"  # not a name a writer makes
    for p in (partial, running, mine):
        p.mkdir()
    other.write_bytes(b"PK half")
    assert remove_dead_leftovers(tmp_path) == [partial, other]
    assert running.is_dir() and mine.is_dir()  # a live writer's, and not a writer's
    # killed between moving the old dataset aside and renaming the new one in
    generate_dataset(out, TINY, progress=False)
    old = tmp_path / f".d.zarr.old-{dead}-ef56"
    os.replace(out, old)
    with pytest.raises(FileExistsError, match="overwrite"):  # it is back, so not overwritten
        with staged_output(out):
            pass
    assert out.is_dir() and not old.exists() and (out / ".zattrs").is_file()


def test_an_unwritable_output_folder_is_one_clear_error(tmp_path, monkeypatch):
    parent = tmp_path / "ro"
    parent.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, m: False if str(p) == str(parent) else real(p, m))
    with pytest.raises(PermissionError, match=f"{parent} is not writable"):
        generate_dataset(parent / "d.zarr", TINY, progress=False)
    assert list(parent.iterdir()) == []


def test_a_read_only_session_is_refused_before_anything_is_written(tmp_path, monkeypatch):
    session = tmp_path / "session"
    (session / "streams").mkdir(parents=True)
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, m: False if str(p) == str(session) else real(p, m))
    with pytest.raises(SessionError, match="not writable"):
        process_session(session, tmp_path / "out.zarr")
    assert not (tmp_path / "out.zarr").exists()


def test_one_error_line_names_the_project_error_under_a_library_one():
    try:
        try:
            raise StoreError("/d.zarr: data/tactile_combined chunk '3.0.0.0' is truncated")
        except StoreError as inner:
            raise RuntimeError("worker 0 failed:\nTraceback ...") from inner
    except RuntimeError as err:
        line = error_line(err)
    assert line == "/d.zarr: data/tactile_combined chunk '3.0.0.0' is truncated"
    assert error_line(RuntimeError("plain")).startswith("RuntimeError: plain")
    assert json.dumps(line)  # one line


def test_appending_into_an_unwritable_folder_is_one_clear_error(tmp_path, monkeypatch):
    from exumi_jax.data.store import create_dataset

    real = os.access
    monkeypatch.setattr(os, "access", lambda p, m: False if str(p) == str(tmp_path) else real(p, m))
    with pytest.raises(PermissionError, match="cannot create a dataset in .* \\(not writable\\)"):
        create_dataset(tmp_path / "s.zarr")  # what process_session does for a new out=
    assert list(tmp_path.iterdir()) == []


def test_the_default_dataset_cache_cleans_a_killed_generators_sibling(tmp_path):
    from exumi_jax.sim.default_dataset import DataConfig, resolve_dataset

    cfg = DataConfig(cache_dir=str(tmp_path), synthetic=TINY)
    first = resolve_dataset(cfg, progress=False)
    shutil.rmtree(first)
    killed = tmp_path / f".{first.name}.partial-{_dead_pid()}-0a0b"
    killed.mkdir()
    assert resolve_dataset(cfg, progress=False) == first
    assert sorted(p.name for p in tmp_path.iterdir()) == [first.name]
