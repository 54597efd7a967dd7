"""Simulated worlds: the synthetic play world, the closed-loop tactile tasks, the disc check."""
