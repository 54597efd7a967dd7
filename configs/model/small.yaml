# Default size: trains in minutes on a CPU.
name: small
resolution: 64
vae: {downsample: 8, latent_channels: 8, base_channels: 32}
fusion: {width: 128, depth: 4, heads: 4, patch_size: 1}
diffusion: {width: 256, depth: 3, train_steps: 1000, sample_steps: 10}
rgb_encoder: {width: 32}
