# Default size: 64 x 64 tactile, KL-F8 (8 x 8 x 8 latents), 4 + 2 layers of width 128.
name: small
resolution: 64
rgb_resolution: 64
vae: {base_channels: 16, channel_mult: [1, 2, 2, 4], latent_channels: 8, blocks: 1}
fusion: {width: 128, depth: 4, decoder_depth: 2, heads: 4, patch_size: 1, max_mask_ratio: 0.5, max_offset: 64}
diffusion: {width: 256, depth: 3, train_steps: 1000, sample_steps: 10}
rgb_width: 16
