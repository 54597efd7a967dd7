"""The batch contracts: TPP's keys, frame counts and the action width, and the policy's
observation and action keys (at the end), in one place.

The data pipeline (:mod:`exumi_jax.data.pipeline`) makes these samples, the model
(:class:`exumi_jax.models.tpp.TPP`, ``TPP.batch_keys``) reads them, and the training step
(:func:`exumi_jax.engine.step.shard_batch`) moves exactly the model's keys to the devices.
This module imports nothing, so every layer, ``models`` included, may import it.

| key | shape (batched) | dtype | meaning |
|---|---|---|---|
| ``tactile_history`` | (B, HISTORY_FRAMES, H, W, 3) | float32 in [0, 1] | sorted history frames, last = current |
| ``tactile_future`` | (B, FUTURE_FRAMES, H, W, 3) | float32 in [0, 1] | the frames to predict |
| ``actions`` | (B, A, ACTION_DIM) | float32, normalized | relative TCP position (3, m) + rot6d (6) + width (1, m) |
| ``rgb`` | (B, H', W', 3) | float32 in [0, 1] | wrist-camera frame at the current time |
| ``frame_indices`` | (B, CHUNK_FRAMES) | int32 | episode frame of each history, then future, frame |

A chunk spans ``CHUNK_FRAMES`` tactile steps: the history is drawn from its first half (the
last history frame is the current one, index ``CURRENT``), the future is its second half.
"""

from __future__ import annotations

__all__ = [
    "HISTORY_FRAMES",
    "FUTURE_FRAMES",
    "CHUNK_FRAMES",
    "CURRENT",
    "ACTION_DIM",
    "TACTILE_HISTORY",
    "TACTILE_FUTURE",
    "ACTIONS",
    "RGB",
    "FRAME_INDICES",
    "TPP_KEYS",
    "OBS_HORIZON",
    "ACTION_HORIZON",
    "OBS_RGB",
    "OBS_PROPRIO",
    "OBS_TACTILE",
    "ACTION",
    "POLICY_KEYS",
]

HISTORY_FRAMES = 4
FUTURE_FRAMES = 4
CHUNK_FRAMES = HISTORY_FRAMES + FUTURE_FRAMES
CURRENT = HISTORY_FRAMES - 1  # index of the current frame in the history
ACTION_DIM = 10  # relative position (3) + rot6d (6) + gripper width (1)

TACTILE_HISTORY = "tactile_history"
TACTILE_FUTURE = "tactile_future"
ACTIONS = "actions"
RGB = "rgb"
FRAME_INDICES = "frame_indices"
TPP_KEYS = (TACTILE_HISTORY, TACTILE_FUTURE, ACTIONS, RGB, FRAME_INDICES)

# ---------------------------------------------------------------- the policy batch
# (exumi_jax.models.policy): observation steps and the action chunk, as in Diffusion Policy / UMI
OBS_HORIZON = 2  # observation steps, the last = the current one
ACTION_HORIZON = 16  # actions predicted per chunk
OBS_RGB = "obs_rgb"  # (B, OBS_HORIZON, H, W, 3) float32 in [0, 1]
OBS_PROPRIO = (
    "obs_proprio"  # (B, OBS_HORIZON, 10) relative TCP pose (pos + rot6d) + width, normalized
)
OBS_TACTILE = "obs_tactile"  # (B, OBS_HORIZON, HISTORY_FRAMES, h, w, 3) float32 in [0, 1]
ACTION = "action"  # (B, ACTION_HORIZON, ACTION_DIM) TCP pose and width relative to now, normalized
POLICY_KEYS = (OBS_RGB, OBS_PROPRIO, OBS_TACTILE, ACTION)
