import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from exumi_jax import geometry
from exumi_jax.hw.controller import ControllerTransform, calibrate


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_reference_transform_composes_camera_and_tcp_offsets():
    # the reference mount, typed in by hand: the camera in the controller frame (m; extrinsic
    # x, y, z angles, deg), and the TCP in the camera frame (m)
    cam_in_ctrl = np.array([0.03227652, -0.0598839, -0.0737011])
    ax, ay, az = np.deg2rad([16.2832578, -1.30209369, 23.76593208])
    tcp_in_cam = np.array([0.0, 0.080, 0.10365])
    r = _rz(az) @ _ry(ay) @ _rx(ax)  # extrinsic: about x first, then y, then z
    ref = ControllerTransform.reference()
    t = ref.T_ctrl_tcp
    np.testing.assert_allclose(t[:3, :3], r, atol=1e-12)
    np.testing.assert_allclose(t[:3, 3], cam_in_ctrl + r @ tcp_in_cam, atol=1e-12)
    np.testing.assert_array_equal(t[3], [0, 0, 0, 1])
    # identity controller pose -> the TCP pose is the transform itself
    tcp = ref.apply(np.array([[0, 0, 0, 0, 0, 0, 1.0]]))
    np.testing.assert_allclose(geometry.pose_to_mat(tcp[:, :3], tcp[:, 3:])[0], t, atol=1e-12)
    # a controller at p, turned 90 deg about the world z: the TCP offset turns with it
    p, turn = np.array([1.0, 2.0, 0.5]), np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    tcp = ref.apply(np.array([[*p, 0, 0, np.sqrt(0.5), np.sqrt(0.5)]]))[0]
    np.testing.assert_allclose(tcp[:3], p + turn @ t[:3, 3], atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(tcp[3:]).as_matrix(), turn @ r, atol=1e-12)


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
