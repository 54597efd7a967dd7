"""The deployment artifact's failure modes: an export that fails or is interrupted leaves the
old artifact (or nothing), only an artifact is ever replaced, absurd observations and broken
or unlisted files are refused with one line naming the key, file, array or index."""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from test_deploy import tiny_policy_run

from exumi_jax import deploy
from exumi_jax.export import export

CPU = ("cpu",)  # lowering for one platform keeps each export to a few seconds


@pytest.fixture(scope="module")
def trained(peg_demos, tmp_path_factory) -> tuple[Path, Path]:
    """``(run dir, artifact)`` of the tiny policy run test_deploy.py exports (trained once)."""
    run_dir = tiny_policy_run(peg_demos, tmp_path_factory)
    return run_dir, export(run_dir, tmp_path_factory.mktemp("reliability") / "art", platforms=CPU)


@pytest.fixture(scope="module")
def policy(trained) -> deploy.Policy:
    return deploy.load(trained[1])


def _obs(spec: dict) -> dict[str, np.ndarray]:
    """One plausible observation of batch 1: black images, the TCP 0.4 m ahead turned half a
    turn about x, the gripper 4 cm open."""
    values = {"robot0_eef_pos": [0.4, 0.0, 0.2], "robot0_eef_rot_axis_angle": [np.pi, 0.0, 0.0],
              "robot0_gripper_width": [0.04]}  # fmt: skip
    return {k: np.asarray(values[k], np.float32)[None] if k in values
            else np.zeros([1, *s["shape"][1:]], s["dtype"]) for k, s in spec.items()}  # fmt: skip


def _manifest(art: Path) -> dict:
    return json.loads((art / deploy.MANIFEST).read_text())


def _write_manifest(art: Path, m: dict) -> None:
    (art / deploy.MANIFEST).write_text(json.dumps(m))


def _rewrite_params(art: Path, change) -> None:
    """``params.npz`` replaced by ``change(dict of arrays)`` with its manifest entry updated, so
    only the content is wrong, not the checksum."""
    with np.load(art / deploy.PARAMS) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(art / deploy.PARAMS, **change(arrays))
    m = _manifest(art)
    m["files"][deploy.PARAMS]["sha256"] = deploy.sha256_file(art / deploy.PARAMS)
    _write_manifest(art, m)


def _leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


def _dead_pid() -> int:
    child = subprocess.Popen(["true"])
    child.wait()  # reaped: the pid names no process
    return child.pid


# ----------------------------------------------------------------- 1. export replaces atomically
def test_a_failed_overwrite_keeps_the_old_artifact(trained, tmp_path):
    """``experiments.export overwrite=true step=999`` fails before anything is replaced."""
    from experiments.export import ExportConfig
    from experiments.export import run as export_cli

    run_dir, art = trained
    old = shutil.copytree(art, tmp_path / "art")
    before = _manifest(old)
    with pytest.raises(FileNotFoundError, match="no checkpoint at step 999"):
        export_cli(ExportConfig(checkpoint=str(run_dir), out=str(old), step=999, overwrite=True,
                                platforms=list(CPU)))  # fmt: skip
    assert deploy.read_manifest(old) == before
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize(
    "manifest",
    ['{"name": "dashboard", "version": "2.1"}', "not json {", '{"format": "exumi-deploy"}'],
    ids=["web-app", "not-json", "no-version"],
)
def test_a_folder_that_is_not_an_artifact_is_never_replaced(trained, tmp_path, manifest):
    app = tmp_path / "app"
    app.mkdir()
    (app / "manifest.json").write_text(manifest)
    (app / "index.html").write_text("<html></html>")
    with pytest.raises(FileExistsError, match=f"{app} exists and is not an exumi-deploy") as err:
        export(trained[0], app, platforms=CPU, overwrite=True)
    assert "\n" not in str(err.value)
    assert sorted(p.name for p in app.iterdir()) == ["index.html", "manifest.json"]
    assert (app / "manifest.json").read_text() == manifest


def _fail_writing_params(monkeypatch, error: BaseException) -> None:
    """``params.npz`` half written, then ``error`` (a full disk, or Ctrl-C)."""

    def savez(path, **arrays):
        Path(path).write_bytes(b"PK\x03\x04 half")
        raise error

    monkeypatch.setattr(np, "savez", savez)


@pytest.mark.parametrize(
    "error",
    [OSError(errno.ENOSPC, "No space left on device"), KeyboardInterrupt()],
    ids=["disk-full", "ctrl-c"],
)
def test_an_interrupted_export_leaves_nothing_and_a_retry_works(
    trained, tmp_path, monkeypatch, error
):
    out = tmp_path / "art"
    with monkeypatch.context() as m:
        _fail_writing_params(m, error)
        with pytest.raises(type(error)):
            export(trained[0], out, platforms=CPU)
    assert not out.exists() and _leftovers(tmp_path) == []
    assert isinstance(deploy.load(export(trained[0], out, platforms=CPU)), deploy.Policy)


def test_an_overwrite_that_fails_midway_keeps_the_old_one_and_a_retry_replaces_it(
    trained, tmp_path, monkeypatch
):
    """An artifact of an older format version is one of ours: replaced, but only whole."""
    old = shutil.copytree(trained[1], tmp_path / "art")
    _write_manifest(old, {**_manifest(old), "format_version": 0})
    before = (old / deploy.MANIFEST).read_text()
    with monkeypatch.context() as m:
        _fail_writing_params(m, OSError(errno.ENOSPC, "No space left on device"))
        with pytest.raises(OSError, match="No space left"):
            export(trained[0], old, platforms=CPU, overwrite=True)
    assert (old / deploy.MANIFEST).read_text() == before and _leftovers(tmp_path) == []
    export(trained[0], old, platforms=CPU, overwrite=True)
    assert deploy.read_manifest(old)["format_version"] == deploy.FORMAT_VERSION
    assert _leftovers(tmp_path) == []


def test_dead_writers_leftovers_are_cleaned_up_by_the_next_export(trained, tmp_path):
    """A killed export's half-written copy goes; a live writer's stays; an artifact moved aside
    by a writer killed between its two renames is put back."""
    dead, live = _dead_pid(), os.getppid()
    for name in (f".art.partial-{dead}-ab12", f".other.partial-{dead}", f".art.partial-{live}"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "params.npz").write_bytes(b"half")
    shutil.copytree(trained[1], tmp_path / f".kept.replaced-{dead}-cd34")
    (tmp_path / ".hidden.partial-notapid").mkdir()  # not a name export makes: left alone
    with pytest.raises(FileNotFoundError, match="no checkpoint at step 999"):
        export(trained[0], tmp_path / "art", step=999)
    assert _leftovers(tmp_path) == [f".art.partial-{live}", ".hidden.partial-notapid"]
    assert deploy.read_manifest(tmp_path / "kept")["kind"] == "policy"


# ----------------------------------------------------------------- 2. observations
@pytest.mark.parametrize(
    ("key", "row", "match"),
    [
        ("robot0_eef_pos", [0.4, np.nan, 0.2], r"'robot0_eef_pos'\[0, 1\] = nan is not finite"),
        ("robot0_eef_pos", [0.4, 0.0, -np.inf], r"'robot0_eef_pos'\[0, 2\] = -inf is not finite"),
        ("robot0_eef_pos", [25.0, 0.0, 0.2], r"'robot0_eef_pos'\[0, 0\] = 25 m is outside"),
        ("robot0_gripper_width", [-0.2], r"'robot0_gripper_width'\[0, 0\] = -0.2 m is outside"),
        ("robot0_gripper_width", [3.0], r"'robot0_gripper_width'\[0, 0\] = 3 m is outside"),
        ("robot0_eef_rot_axis_angle", [9.0, 0.0, 0.0],
         r"'robot0_eef_rot_axis_angle'\[0\] = \[9, 0, 0\] has norm 9 rad"),
        ("robot0_eef_rot_axis_angle", [0.0, np.nan, 0.0],
         r"'robot0_eef_rot_axis_angle'\[0, 1\] = nan is not finite"),
    ],
)  # fmt: skip
def test_absurd_observations_are_refused_before_the_queue(policy, key, row, match):
    obs = _obs(policy.spec)
    bad = {**obs, key: np.asarray([row], np.float64)}
    policy.reset()
    with pytest.raises(deploy.ObservationError, match=match) as err:
        policy(bad)  # the first step: nothing planned, nothing remembered
    assert "\n" not in str(err.value) and policy.queue is None and policy.history == []
    assert np.isfinite(policy(obs)).all()
    queue, history = policy.queue.copy(), list(policy.history)
    with pytest.raises(deploy.ObservationError, match=match):
        policy(bad)  # later: the queued actions and the history stay as they were
    np.testing.assert_array_equal(policy.queue, queue)
    assert len(policy.history) == len(history)


def test_the_rotation_vector_limit_lets_every_rotation_through(policy):
    policy.reset()
    obs = _obs(policy.spec)
    rv = np.asarray([[0.0, 0.0, 2 * np.pi]], np.float32)  # a full turn: the identity
    assert (
        deploy.ROTVEC_NORM_LIMIT_RAD > 2 * np.pi
        and np.isfinite(policy({**obs, "robot0_eef_rot_axis_angle": rv})).all()
    )


def test_float_images_outside_0_1_are_refused(policy):
    """A float image (the encoder's and the policy's images given as floats) lies in [0, 1]."""
    spec = {"tactile_combined": {"shape": [-1, 4, 2, 2, 3], "dtype": "float32"}}
    x = np.full((1, 4, 2, 2, 3), 0.5, np.float32)
    deploy.check_inputs(spec, {"tactile_combined": x}, "tactile_encoder e")
    for value, what in ((1.5, "1.5 is outside"), (np.nan, "nan is not finite")):
        y = x.copy()
        y[0, 1, 0, 0, 2] = value
        with pytest.raises(deploy.ObservationError,
                           match=rf"'tactile_combined'\[0, 1, 0, 0, 2\] = {what}"):  # fmt: skip
            deploy.check_inputs(spec, {"tactile_combined": y}, "tactile_encoder e")


def test_a_program_that_returns_nan_queues_nothing(trained):
    policy = deploy.load(trained[1])
    policy.program.params[-1] = policy.program.params[-1] * np.nan  # the output layer
    with pytest.raises(deploy.ArtifactError, match="non-finite actions"):
        policy(_obs(policy.spec))
    assert policy.queue is None and policy.last_chunk is None and policy.plans == 0


# ----------------------------------------------------------------- 3. files and parameters
@pytest.mark.parametrize(
    "name", ["params.npz", "function.jaxexport", "stats.json", "config.json",
             "tactile_calibration.npz"],
)  # fmt: skip
def test_every_file_the_runtime_reads_needs_its_manifest_entry(trained, tmp_path, name):
    art = shutil.copytree(trained[1], tmp_path / "a")
    m = _manifest(art)
    del m["files"][name]
    _write_manifest(art, m)
    with pytest.raises(deploy.ArtifactError, match=f"{name} is not listed in the manifest"):
        deploy.load(art)


def test_non_finite_parameters_are_refused_at_load(trained, tmp_path):
    art = shutil.copytree(trained[1], tmp_path / "a")
    names = _manifest(art)["parameters"]["names"]

    def poison(arrays):
        arrays["p0005"] = arrays["p0005"].copy()
        arrays["p0005"].flat[3] = np.nan
        return arrays

    _rewrite_params(art, poison)
    with pytest.raises(deploy.ArtifactError, match=r"params.npz: p0005 .* 1 non-finite") as err:
        deploy.load(art)
    assert names[5] in str(err.value)


# ----------------------------------------------------------------- 4. one-line errors
@pytest.mark.parametrize("key", ["inputs", "files", "kind", "batch", "policy", "prng_impl"])
def test_a_manifest_missing_a_section_names_it(trained, tmp_path, key):
    art = shutil.copytree(trained[1], tmp_path / "a")
    m = _manifest(art)
    del m[key]
    _write_manifest(art, m)
    with pytest.raises(deploy.ArtifactError, match=f"manifest.json: no {key!r}") as err:
        deploy.load(art)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda m: m["inputs"]["camera0_rgb"]["shape"].__setitem__(0, 0),
         r"inputs\['camera0_rgb'\] shape \[0, 32, 32, 3\]"),
        (lambda m: m["inputs"]["robot0_eef_pos"].__setitem__("shape", [-1, -3]),
         r"inputs\['robot0_eef_pos'\] shape \[-1, -3\]"),
        (lambda m: m["inputs"]["robot0_eef_pos"].__setitem__("dtype", "float77"),
         r"inputs\['robot0_eef_pos'\] dtype 'float77'"),
        (lambda m: m.__setitem__("batch", 0), r"batch 0"),
    ],
    ids=["batch-0", "negative-size", "dtype", "program-batch-0"],
)  # fmt: skip
def test_an_impossible_input_spec_is_refused_at_load(trained, tmp_path, change, match):
    art = shutil.copytree(trained[1], tmp_path / "a")
    m = _manifest(art)
    change(m)
    _write_manifest(art, m)
    with pytest.raises(deploy.ArtifactError, match=match):
        deploy.load(art)


@pytest.mark.parametrize("how", ["shape", "dtype", "count"])
def test_parameters_that_do_not_fit_the_program_are_refused_at_load(trained, tmp_path, how):
    art = shutil.copytree(trained[1], tmp_path / "a")
    with np.load(art / deploy.PARAMS) as z:
        first, count = z["p0000"], len(z.files)
    want = re.escape(f"the program expects {list(first.shape)} float32")
    if how == "shape":
        wrong = np.zeros((first.shape[0] + 1, *first.shape[1:]), np.float32)
        change = lambda a: {**a, "p0000": wrong}  # noqa: E731
        match = (
            rf"params.npz: p0000 .* has shape {re.escape(str(list(wrong.shape)))} float32, {want}"
        )
    elif how == "dtype":
        change = lambda a: {**a, "p0000": a["p0000"].astype(np.float16)}  # noqa: E731
        match = rf"params.npz: p0000 .* float16, {want}"
    else:
        change = lambda a: {k: v for k, v in a.items() if k != max(a)}  # noqa: E731
        match = rf"params.npz: {count - 1} arrays, the program takes {count}"
    _rewrite_params(art, change)
    with pytest.raises(deploy.ArtifactError, match=match):
        deploy.load(art)
