import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from exumi_jax.hw.quest import SWAP_YZ, PoseReceiver, parse_message, unity_to_task


def test_both_dialects():
    w = parse_message("WF,0.1,1.2,0.3,0,0,0,1")
    assert w.kind == "world" and w.recording is None
    np.testing.assert_allclose(w.pos, [0.1, 0.3, 1.2])  # Unity y-up -> z-up
    e = parse_message("EE,Y,1,2,3,0,0,0,1\n")
    assert e.kind == "controller" and e.recording is True
    assert parse_message("EE,N,1,2,3,0,0,0,1").recording is False


@pytest.mark.parametrize(
    "bad",
    [
        "",
        "garbage",
        "WF,1,2,3",
        "EE,X,1,2,3,0,0,0,1",
        "WF,a,b,c,0,0,0,1",
        "WF,1,2,3,0,0,0,0",
        "WF,nan,2,3,0,0,0,1",
        "EE,Y,1,2,3,0,0,0,1,9",
        None,
        "\x00\xff",
    ],
)
def test_garbage_and_truncated_give_none(bad):
    assert parse_message(bad) is None


def test_conversion_is_a_proper_rotation_and_an_involution():
    q = Rotation.random(5, random_state=0).as_quat()
    p = np.random.default_rng(0).normal(size=(5, 3))
    for pi, qi in zip(p, q, strict=True):
        p2, q2 = unity_to_task(pi, qi)
        r2 = Rotation.from_quat(q2).as_matrix()
        assert np.isclose(np.linalg.det(r2), 1.0)
        np.testing.assert_allclose(
            r2, SWAP_YZ @ Rotation.from_quat(qi).as_matrix() @ SWAP_YZ, atol=1e-12
        )
        p3, q3 = unity_to_task(p2, q2)
        np.testing.assert_allclose(p3, pi)
        assert abs(np.dot(q3, qi)) == pytest.approx(1.0)
    # a rotation about Unity's up axis (y) becomes a rotation about z, reversed in sense
    _, qz = unity_to_task(np.zeros(3), Rotation.from_rotvec([0, 0.3, 0]).as_quat())
    np.testing.assert_allclose(Rotation.from_quat(qz).as_rotvec(), [0, 0, -0.3], atol=1e-12)


def test_legacy_dialect_wrist_then_head():
    w = parse_message("WorldFrame,0.1,1.2,0.3,0,0,0,1")
    assert w.kind == "world"
    np.testing.assert_allclose(w.pos, [0.1, 0.3, 1.2])
    m = parse_message("YRHand,1,2,3,0,0,0,1,Head,4,5,6,0,0,0,1")
    assert m.kind == "controller" and m.recording is True
    np.testing.assert_allclose(m.pos, [1, 3, 2])
    np.testing.assert_allclose(m.head_pos, [4, 6, 5])
    assert parse_message("NRHand,1,2,3,0,0,0,1,4,5,6,0,0,0,1").recording is False
    for bad in ("YRHand,1,2,3,0,0,0,1", "XRHand,1,2,3,0,0,0,1,4,5,6,0,0,0,1", "WorldFrame,1,2"):
        assert parse_message(bad) is None


def _world_relative(world, ctrl):
    from exumi_jax import geometry

    tw = geometry.pose_to_mat(*unity_to_task(world[:3], world[3:]))
    tc = geometry.pose_to_mat(*unity_to_task(ctrl[:3], ctrl[3:]))
    return geometry.invert_pose_mat(tw) @ tc


def test_receiver_logic_counts_and_world_relative_poses():
    from exumi_jax import geometry

    got = []
    rx = PoseReceiver(sink=lambda t, p, r: got.append((t, p, r)))
    rx.handle(b"EE,Y,1,2,3,0,0,0,1", 1.0)  # before any world frame
    rx.handle(b"\xff\xfegarbage", 1.1)
    q = Rotation.from_rotvec([0.2, -0.4, 0.1]).as_quat()
    world = np.array([0.5, 1.0, -0.2, *q])
    rx.handle("WF," + ",".join(map(str, world)), 1.2)
    ctrl = np.array([0.7, 1.1, 0.1, *Rotation.from_rotvec([0, 0.3, 0]).as_quat()])
    rx.handle("EE,Y," + ",".join(map(str, ctrl)), 1.3)
    rx.handle("EE,N," + ",".join(map(str, ctrl)), 1.3)  # same receipt time: out of order
    rx.handle("EE,N," + ",".join(map(str, ctrl)), 1.4)
    c = rx.counters
    assert (c.received, c.written, c.dropped) == (6, 2, 3)  # + 1 world frame
    assert c.drops == {"before_world": 1, "malformed": 1, "out_of_order": 1}
    assert [g[0] for g in got] == [1.3, 1.4] and [g[2] for g in got] == [True, False]
    want = _world_relative(world, ctrl)
    np.testing.assert_allclose(geometry.pose_to_mat(got[0][1][:3], got[0][1][3:]), want, atol=1e-9)


def test_receiver_over_udp_with_a_mixed_trace_and_clean_stop():
    import socket
    import time

    got = []
    rx = PoseReceiver(port=0, host="127.0.0.1", sink=lambda t, p, r: got.append(t)).start()
    trace = ["EE,N,0,0,0,0,0,0,1", "WF,0,0,0,0,0,0,1", "junk,,,", "WorldFrame,0,0,0,0,0,0,1"]
    trace += [f"EE,Y,{0.01 * i},0,0,0,0,0,1" for i in range(20)]
    trace += [f"YRHand,{0.01 * i},0,0,0,0,0,1,Head,0,1,0,0,0,0,1" for i in range(20)]
    trace += ["EE,Y,1,2", "\x00\x01"]
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for msg in trace:
        tx.sendto(msg.encode(), ("127.0.0.1", rx.port))
        time.sleep(0.002)
    tx.close()
    deadline = time.monotonic() + 3
    while rx.counters.received < len(trace) and time.monotonic() < deadline:
        time.sleep(0.01)
    t0 = time.monotonic()
    rx.stop()
    assert time.monotonic() - t0 < 1.0 and not rx.alive  # recv has a timeout
    c = rx.counters
    assert c.received == len(trace)
    assert c.drops["malformed"] == 3 and c.drops["before_world"] == 1
    assert c.written + c.drops.get("out_of_order", 0) == 40
    assert len(got) == c.written and np.all(np.diff(got) > 0)
    assert c.extra["world_updates"] == 2


def test_second_receiver_on_the_same_port_fails_clearly():
    rx = PoseReceiver(port=0, host="127.0.0.1").start()
    try:
        with pytest.raises(RuntimeError, match="another recorder"):
            PoseReceiver(port=rx.port, host="127.0.0.1").start()
    finally:
        rx.stop()
