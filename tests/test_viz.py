"""The package's plots (exumi_jax/viz.py): the 9DTact colour map and figures that save."""

import numpy as np
import pytest

from exumi_jax import viz


def test_colour_map_red_is_darker_green_is_brighter():
    img = np.zeros((3, 5, 3), np.uint8)
    img[..., 0], img[..., 1], img[..., 2] = 200, 40, 90  # grey, brighter, darker
    rgb = viz.tactile_rgb(img)
    assert rgb.dtype == np.uint8 and (rgb[..., 0] == 90).all() and (rgb[..., 1] == 40).all()
    assert (rgb[..., 2] == 0).all()
    f = viz.tactile_float(img)
    assert f.dtype == np.float32 and f[0, 0, 0] == pytest.approx(90 / 255)
    assert viz.tactile_float(np.full((2, 2, 3), 1.5, np.float32)).max() == 1.0  # clipped


def test_figures_save_and_reject_a_frame_outside_the_episode(tmp_path):
    rng = np.random.default_rng(0)
    n = 7
    lowdim = {"timestamp": np.arange(n) / 30.0, "robot0_eef_pos": rng.normal(size=(n, 3)),
              "robot0_gripper_width": rng.uniform(0, 0.08, (n, 1))}  # fmt: skip
    rgb = rng.integers(0, 255, (11, 13, 3), dtype=np.uint8)
    tac = rng.integers(0, 255, (5, 14, 3), dtype=np.uint8)
    frames = rng.uniform(size=(3, 4, 5, 7, 3)).astype(np.float32)
    demos = [{"video": "a.mp4", "kept": True, "reason": "", "start": 10.0, "seconds": 3.0},
             {"video": "b.mp4", "kept": False, "reason": "too short", "start": None, "seconds": 0.1}]  # fmt: skip
    figures = [
        viz.episode_figure(lowdim, 3, rgb, tac),
        viz.prediction_figure(frames, frames, frames, rows=2, extra={"shuf": frames}),
        viz.activity_figure(rng.uniform(size=50), rng.uniform(size=20), 0.01),
        viz.latency_figure(np.arange(20.0), rng.normal(size=20), np.arange(40.0) / 2,
                           rng.normal(size=40), 0.05, 1, {"latency_s": [0, 0.1], "mse": [1, -1]}),
        viz.demo_timeline_figure(demos),
        viz.step_mse_figure({"model": [1, 2, 3, 4]}),
        viz.metric_curves_figure([10, 20], {"val/mse": [1.0, 0.5]}),
        viz.ablation_figure(["a", "b"], [1.0, 2.0], [0.1, 0.2], [[0.9, 1.1], [2.0]], 1.5),
    ]  # fmt: skip
    for i, fig in enumerate(figures):
        assert viz.save_figure(fig, tmp_path / "sub" / f"{i}.png").stat().st_size > 1000
    with pytest.raises(IndexError, match="outside the episode's 7 frames"):
        viz.episode_figure(lowdim, 7, rgb, tac)
