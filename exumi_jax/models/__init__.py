"""flax.nnx modules (VAE, fusion transformer, diffusion head, TPP, BYOL, policy); no I/O."""
