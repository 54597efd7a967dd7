# CPU-test size: 32 x 32 tactile, 8 x 8 latents, a 2 + 1 layer transformer of width 32.
name: tiny
resolution: 32
rgb_resolution: 32
vae: {base_channels: 8, channel_mult: [1, 2, 2], latent_channels: 4, blocks: 1}
fusion: {width: 32, depth: 2, decoder_depth: 1, heads: 2, patch_size: 1, max_mask_ratio: 0.5, max_offset: 64}
diffusion: {width: 64, depth: 2, train_steps: 1000, sample_steps: 4}
rgb_width: 8
