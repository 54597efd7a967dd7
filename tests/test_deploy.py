"""The deployment artifact: export, load without the training stack, equal outputs, clear errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import tiny_policy_cfg

from exumi_jax import deploy
from exumi_jax.assets import SENSOR_LEFT
from exumi_jax.data import tactile
from exumi_jax.export import export
from exumi_jax.policy.runner import PolicyController
from exumi_jax.policy.trainer import load_policy, run
from exumi_jax.sim.tasks import make_task

SEED = 1_000_000
STEPS = 19  # three plans of 8 actions, the last one partly used


_RUNS: dict[str, Path] = {}


def tiny_policy_run(peg_demos: Path, tmp_path_factory) -> Path:
    """The tiny policy run the artifact tests export, trained once per session (this module
    and test_artifact_reliability.py share it; each exports into its own folders)."""
    if str(peg_demos) not in _RUNS:
        root = tmp_path_factory.mktemp("deploy_run")
        run(tiny_policy_cfg(peg_demos, root / "run"), progress=False)
        _RUNS[str(peg_demos)] = root / "run"
    return _RUNS[str(peg_demos)]


@pytest.fixture(scope="module")
def artifact(peg_demos, tmp_path_factory):
    run_dir = tiny_policy_run(peg_demos, tmp_path_factory)
    return run_dir, export(run_dir, tmp_path_factory.mktemp("deploy") / "art")


@pytest.fixture(scope="module")
def recorded(artifact):
    """A closed-loop episode of the in-process controller: its observations and actions."""
    run_dir, _ = artifact
    policy = load_policy(run_dir)
    env, ctrl = make_task("peg_in_hole", policy.env), PolicyController(policy)
    obs, frames, actions = env.reset(SEED), [], []
    ctrl.reset(SEED)
    for _ in range(STEPS):
        frames.append(obs)
        actions.append(ctrl(obs)[0])
        obs, done, _ = env.step(actions[-1][None])
        if done:  # an untrained policy can end an episode early: go on in the next one
            obs = env.reset(SEED + len(frames))
    return frames, np.stack(actions)


def test_manifest_describes_the_artifact(artifact):
    _, art = artifact
    m = json.loads((art / "manifest.json").read_text())
    assert m["format"] == deploy.FORMAT and m["format_version"] == deploy.FORMAT_VERSION
    assert m["kind"] == "policy" and m["source"]["step"] == 6 and m["batch"] == -1
    assert set(m["files"]) == {"function.jaxexport", "params.npz", "stats.json", "config.json",
                               "tactile_calibration.npz"}  # fmt: skip
    assert m["policy"]["control_hz"] == 10.0 and m["policy"]["action_execute"] == 8
    assert m["inputs"]["robot0_eef_pos"]["unit"] == "m" and "git_commit" in m["code"]
    assert m["check"]["max_abs_diff"] < 1e-5  # the serialized program against the jitted model
    with pytest.raises(FileExistsError, match="overwrite"):
        export(artifact[0], art)


def test_a_fresh_process_without_flax_reproduces_the_controller(artifact, recorded, tmp_path):
    """The artifact replays the controller's episode in a process that imports only
    ``exumi_jax.deploy`` (jax + numpy): every action equal to float tolerance."""
    _, art = artifact
    frames, want = recorded
    keys = list(deploy.load(art).spec)
    np.savez(tmp_path / "obs.npz", **{k: np.stack([f[k] for f in frames]) for k in keys})
    script = f"""
import json, sys
import numpy as np
from exumi_jax import deploy
policy = deploy.load({str(art)!r})
obs = np.load({str(tmp_path / "obs.npz")!r})
policy.reset({SEED})
acts = [policy({{k: obs[k][i][None] for k in obs.files}})[0] for i in range({STEPS})]
np.save({str(tmp_path / "acts.npy")!r}, np.stack(acts))
heavy = ("flax", "exumi_jax.models", "exumi_jax.engine", "exumi_jax.pretraining", "exumi_jax.policy", "exumi_jax.studies", "exumi_jax.sim", "cv2",
         "optax", "orbax", "hydra")
print(json.dumps({{"imported": sorted(m for m in sys.modules if m.startswith(heavy)),
                  "plans": policy.plans}}))
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=300, check=True)  # fmt: skip
    info = json.loads(out.stdout.strip().splitlines()[-1])
    assert info["imported"] == [] and info["plans"] == 3
    np.testing.assert_allclose(np.load(tmp_path / "acts.npy"), want, atol=1e-5)


def test_a_batch_of_robots_plans_together(artifact, recorded):
    policy = deploy.load(artifact[1])
    frames, _ = recorded
    obs = {k: np.stack([frames[0][k]] * 3) for k in policy.spec}
    act = policy(obs)
    assert (
        act.shape == (3, 10) and np.isfinite(act).all() and policy.last_chunk.shape == (3, 16, 10)
    )
    with pytest.raises(ValueError, match="batch 3"):  # the history holds 3 robots
        policy({k: v[:2] for k, v in obs.items()})


def test_bad_inputs_get_their_own_message(artifact, recorded):
    policy = deploy.load(artifact[1])
    obs = {k: np.asarray(v)[None] for k, v in recorded[0][0].items() if k in policy.spec}
    with pytest.raises(KeyError, match="missing input 'tactile_combined'"):
        policy({k: v for k, v in obs.items() if k != "tactile_combined"})
    with pytest.raises(TypeError, match="'camera0_rgb' has dtype float32, expected uint8"):
        policy({**obs, "camera0_rgb": obs["camera0_rgb"].astype(np.float32)})
    with pytest.raises(TypeError, match="'robot0_eef_pos' has dtype int64"):
        policy({**obs, "robot0_eef_pos": np.zeros((1, 3), np.int64)})
    with pytest.raises(ValueError, match=r"'camera0_rgb' has shape \[1, 31, 32, 3\], expected"):
        policy({**obs, "camera0_rgb": obs["camera0_rgb"][:, 1:]})
    with pytest.raises(ValueError, match="'robot0_gripper_width' has shape"):
        policy({**obs, "robot0_gripper_width": np.zeros((2, 1), np.float32)})


def test_a_changed_or_foreign_artifact_is_refused(artifact, tmp_path):
    bad = shutil.copytree(artifact[1], tmp_path / "a")
    with open(bad / "params.npz", "r+b") as f:  # one flipped byte
        f.seek(200)
        b = f.read(1)
        f.seek(200)
        f.write(bytes([b[0] ^ 1]))
    with pytest.raises(deploy.ArtifactError, match="params.npz: checksum mismatch"):
        deploy.load(bad)
    old = shutil.copytree(artifact[1], tmp_path / "b")
    m = json.loads((old / "manifest.json").read_text())
    (old / "manifest.json").write_text(json.dumps({**m, "format_version": 99}))
    with pytest.raises(deploy.ArtifactError, match="format version 99, this .* reads version 1"):
        deploy.load(old)
    (old / "manifest.json").write_text(json.dumps(m))
    (old / "stats.json").unlink()
    with pytest.raises(deploy.ArtifactError, match="stats.json is listed in the manifest but"):
        deploy.load(old)
    with pytest.raises(deploy.ArtifactError, match="no manifest.json"):
        deploy.load(tmp_path)


def _raw_pair(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Raw 9DTact frames ``(n, 480, 640, 3)`` BGR of both pads: the released no-contact and
    pressed frames blended (the right pad presses less)."""
    cam = SENSOR_LEFT / "camera_calibration"
    ref = cv2.imread(str(cam / "ref.png")).astype(np.float32)
    press = cv2.imread(str(cam / "sample.png")).astype(np.float32)
    blend = [np.clip(ref + c * (press - ref), 0, 255).astype(np.uint8)
             for c in np.linspace(0.2, 1.0, 2 * n)]  # fmt: skip
    return np.stack(blend[:n]), np.stack(blend[n:]) // 2 + 60


def test_raw_9dtact_frames_equal_processed_frames(artifact, recorded):
    policy = deploy.load(artifact[1])
    left, right = _raw_pair(2)
    got = policy.tactile(left, right)
    # the dataset pipeline (exumi_jax.data.demo) on the same frames
    calib = tactile.load_calibration(SENSOR_LEFT)
    res = policy.manifest["tactile_processing"]["resolution"]

    def pad(raw):
        grey = tactile.to_gray(tactile.rectify_crop(raw, calib))
        rep = tactile.representation(grey, calib.reference_gray(), 7.0)
        return cv2.resize(rep, (res // 2, res), interpolation=cv2.INTER_AREA)

    want = np.stack([tactile.combine(pad(a), pad(b)) for a, b in zip(left, right, strict=True)])
    assert got.shape == want.shape == (2, res, res, 3)
    diff = np.abs(got.astype(int) - want.astype(int))
    assert diff.max() <= 1 and np.mean(diff == 0) > 0.99  # float rounding at .5 only
    assert want[..., 2].max() > 100  # the press shows
    np.testing.assert_array_equal(
        deploy.bgr_to_gray(left[0]), cv2.cvtColor(left[0], cv2.COLOR_BGR2GRAY)
    )
    # the policy given raw frames acts as given the frames they process to
    obs = {k: np.asarray(v)[None] for k, v in recorded[0][0].items() if k in policy.spec}
    a = policy({**obs, "tactile_combined": got[:1]})
    policy.reset()
    raw = {k: v for k, v in obs.items() if k != "tactile_combined"}
    b = policy({**raw, "tactile_left_raw": left[:1], "tactile_right_raw": right[:1]})
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="tactile_left_raw"):
        policy({**raw, "tactile_left_raw": left[:1, :100], "tactile_right_raw": right[:1]})


def test_export_cli_names_what_it_wrote(artifact, tmp_path, capsys):
    from experiments.export import ExportConfig
    from experiments.export import run as export_cli

    export_cli(ExportConfig(checkpoint=str(artifact[0]), out=str(tmp_path / "cli"),
                            platforms=["cpu"]))  # fmt: skip
    printed = capsys.readouterr().out
    assert "exported the policy" in printed
    assert "input camera0_rgb: [-1, 32, 32, 3] uint8" in printed
    assert deploy.read_manifest(tmp_path / "cli")["platforms"] == ["cpu"]
    with pytest.raises(FileNotFoundError, match="no config.json"):
        export_cli(ExportConfig(checkpoint=str(tmp_path), out=str(tmp_path / "x")))
    with pytest.raises(ValueError, match="what must be policy or tactile_encoder"):
        ExportConfig(checkpoint="r", out="o", what="vae")
