# 64 x 64 tactile, KL-F8 (8 x 8 x 8 latents), 4 + 2 transformer layers of width 128, MLP head
# 3 x 256. The schema defaults (exumi_jax/models/tpp.py::TPPArchitecture) are this preset's
# shapes, so only what differs from them is here, as in every preset.
name: small
vae: {base_channels: 16, channel_mult: [1, 2, 2, 4], latent_channels: 8}
rgb_width: 16
