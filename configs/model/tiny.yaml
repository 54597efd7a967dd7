# CPU-test size: 32 x 32 tactile, 8 x 8 latents, a 2 + 1 layer transformer of width 32.
name: tiny
resolution: 32
rgb_resolution: 32
vae: {base_channels: 8}
fusion: {width: 32, depth: 2, decoder_depth: 1, heads: 2}
diffusion: {width: 64, depth: 2, sample_steps: 4}
rgb_width: 8
