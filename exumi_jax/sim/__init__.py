"""Simulated worlds for checks and tasks (issue #12 moves the synthetic play world here)."""
