# The paper's shapes: 224 x 224 tactile, KL-F16 VAE (14 x 14 x 16 latents, 128 base channels),
# 12 + 12 transformer layers of width 768, per-token MLP head 6 x 1024.
# memory: fusion.remat recomputes each transformer layer inside a rolled lax.scan, vae.remat each
# tactile frame's VAE pass (one frame's activations at a time in the backward pass); both write
# their backward pass out so that its order is fixed by data dependencies (models/layers.py)
# per step: the pixel loss on 1 random future frame and the VAE's own loss on 1 history frame
# (every frame is covered over steps); the full-resolution VAE decoder dominates the step
# with a few GB of RAM free, model.vae.remat=false is faster for more XLA temporaries
# (benchmarks/step_interleaved.py; docs/results/train_step.md)
name: paper
resolution: 224
rgb_resolution: 224
vae: {base_channels: 128, channel_mult: [1, 1, 2, 2, 4], latent_channels: 16, remat: true}
fusion: {width: 768, depth: 12, decoder_depth: 12, heads: 12, remat: true}
diffusion: {width: 1024, depth: 6, sample_steps: 100}
rgb_width: 64
recon_frames: 1
vae_recon_frames: 1
