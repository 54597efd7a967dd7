"""The simulated world on MuJoCo: the exUMI gripper, its two 9DTact pads and the objects.

- :mod:`~exumi_jax.sim.physics.scene`: the MJCF (table, gripper, pads' soft contact) and the
  constants behind it;
- :mod:`~exumi_jax.sim.physics.objects`: the object catalogue
  (:class:`~exumi_jax.sim.physics.objects.ObjectSpec`) and each kind's MJCF body;
- :mod:`~exumi_jax.sim.physics.world`: :class:`~exumi_jax.sim.physics.world.World`, stepping it
  at a control rate from TCP pose and width targets;
- :mod:`~exumi_jax.sim.physics.contacts`: each pad's contact read from MuJoCo, as the sensor
  model's ``Contact`` and ``ContactState`` (so :class:`~exumi_jax.sim.sensor_model.SensorModel`
  renders the 9DTact frames from MuJoCo's state);
- :mod:`~exumi_jax.sim.physics.play`: the scripted play the synthetic play data records;
- :mod:`~exumi_jax.sim.physics.drawing`: the world as the projective wrist camera draws it.

Frames and units follow :mod:`exumi_jax.sim.scene`: metres, seconds, newtons, the world's z up
with the table at z = 0, the TCP frame x along the closing axis, y down in the wrist image and
z along the approach.
"""

import os

# the wrist camera renders offscreen; EGL is MuJoCo's headless OpenGL (a caller's MUJOCO_GL,
# set before mujoco is first imported, wins)
os.environ.setdefault("MUJOCO_GL", "egl")
