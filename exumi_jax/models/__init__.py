"""flax.nnx modules (VAE, fusion transformer, diffusion head, TPP); no I/O."""
