import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from exumi_jax.hw.quest import SWAP_YZ, parse_message, unity_to_task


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
