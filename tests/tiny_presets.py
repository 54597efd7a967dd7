"""Shapes shared by the tests that train: a TPP of 16 x 16 frames that compiles and steps in
seconds on 2 cores (not a test file; imported by test_training, test_run_dir, test_sweep)."""

TINY_MODEL = {
    "name": "tiny",
    "resolution": 16,
    "rgb_resolution": 16,
    "vae": {"base_channels": 4, "channel_mult": [1, 2, 2], "latent_channels": 3},
    "fusion": {"width": 24, "depth": 1, "decoder_depth": 1, "heads": 2},
    "diffusion": {"width": 32, "depth": 2, "sample_steps": 2},
    "rgb_width": 4,
}
