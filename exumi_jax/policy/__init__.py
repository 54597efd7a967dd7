"""The diffusion-policy trainer: its config (``config.py``), the training job and loading a run
(``trainer.py``), and the controller that runs a trained policy (``runner.py``)."""
