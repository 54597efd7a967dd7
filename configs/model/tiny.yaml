# CPU-test size. Bound to the TPP model schema by the pretraining issue.
name: tiny
resolution: 32
vae: {downsample: 4, latent_channels: 4, base_channels: 8}
fusion: {width: 32, depth: 2, heads: 2, patch_size: 1}
diffusion: {width: 64, depth: 2, train_steps: 100, sample_steps: 4}
rgb_encoder: {width: 16}
