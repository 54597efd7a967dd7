import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from exumi_jax import geometry
from exumi_jax.hw.controller import REFERENCE, ControllerTransform, calibrate


def test_reference_transform_composes_camera_and_tcp_offsets():
    t = ControllerTransform.reference().T_ctrl_tcp
    r = Rotation.from_euler("xyz", REFERENCE["camera_euler_deg"], degrees=True).as_matrix()
    np.testing.assert_allclose(t[:3, :3], r)
    np.testing.assert_allclose(t[:3, 3], REFERENCE["camera_offset"] + r @ REFERENCE["tcp_offset"])
    # identity controller pose -> the TCP pose is the transform itself
    tcp = ControllerTransform.reference().apply(np.array([[0, 0, 0, 0, 0, 0, 1.0]]))
    np.testing.assert_allclose(geometry.pose_to_mat(tcp[:, :3], tcp[:, 3:])[0], t, atol=1e-12)


def test_json_roundtrip_both_forms(tmp_path):
    ref = ControllerTransform.reference()
    ref.to_json(tmp_path / "c.json")
    back = ControllerTransform.from_json(tmp_path / "c.json")
    np.testing.assert_allclose(back.T_ctrl_tcp, ref.T_ctrl_tcp)
    (tmp_path / "o.json").write_text(
        '{"camera_offset": [0, 0, 0.1], "camera_euler_deg": [0, 0, 90]}'
    )
    o = ControllerTransform.from_json(tmp_path / "o.json").T_ctrl_tcp
    np.testing.assert_allclose(o[:3, 3], [0, 0, 0.1])
    np.testing.assert_allclose(o[:3, 0], [0, 1, 0], atol=1e-12)
    (tmp_path / "bad.json").write_text('{"T_ctrl_tcp": [[2, 0, 0, 0]]}')
    with pytest.raises(ValueError, match="bad.json"):
        ControllerTransform.from_json(tmp_path / "bad.json")


def _synthetic(n, noise_m, noise_deg, seed=0):
    rng = np.random.default_rng(seed)
    x = ControllerTransform.reference().T_ctrl_tcp
    w = np.eye(4)
    w[:3, :3] = Rotation.from_rotvec([0.1, 0.5, -0.3]).as_matrix()
    w[:3, 3] = [1.0, 2.0, 0.5]
    ctrl = np.concatenate(
        [rng.uniform(-0.4, 0.4, (n, 3)), Rotation.random(n, random_state=seed).as_quat()], 1
    )
    g = w @ geometry.pose_to_mat(ctrl[:, :3], ctrl[:, 3:]) @ x
    pos, quat = geometry.mat_to_pose(g)
    pos = pos + rng.normal(0, noise_m, pos.shape)
    jitter = Rotation.from_rotvec(rng.normal(0, np.deg2rad(noise_deg), (n, 3)))
    quat = (jitter * Rotation.from_quat(quat)).as_quat()
    return ctrl, np.concatenate([pos, quat], 1), x, w


def test_hand_eye_recovers_a_known_transform():
    ctrl, tcp, x, w = _synthetic(17, 0.0, 0.0)
    res = calibrate(ctrl, tcp)
    np.testing.assert_allclose(res.transform.T_ctrl_tcp, x, atol=1e-8)
    np.testing.assert_allclose(res.T_base_world, w, atol=1e-8)
    assert res.pos_rms_m < 1e-8
    # with 1 mm / 0.2 deg measurement noise: sub-millimetre recovery from 30 poses
    ctrl, tcp, x, _ = _synthetic(30, 1e-3, 0.2, seed=3)
    res = calibrate(ctrl, tcp)
    assert np.linalg.norm(res.transform.T_ctrl_tcp[:3, 3] - x[:3, 3]) < 1e-3
    dr = Rotation.from_matrix(res.transform.T_ctrl_tcp[:3, :3].T @ x[:3, :3]).magnitude()
    assert np.rad2deg(dr) < 0.2
    assert 0.5e-3 < res.pos_rms_m < 3e-3  # the residual reports the noise it saw


def test_degenerate_motion_is_refused():
    ctrl, tcp, _, _ = _synthetic(10, 0, 0)
    q = Rotation.from_rotvec(np.outer(np.linspace(0, 1, 10), [0, 0, 1])).as_quat()
    ctrl[:, 3:] = q  # rotation about one axis only
    with pytest.raises(ValueError, match="two different axes"):
        calibrate(ctrl, tcp)
    with pytest.raises(ValueError, match=">= 3"):
        calibrate(ctrl[:2], tcp[:2])
