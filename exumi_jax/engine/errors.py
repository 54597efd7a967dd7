"""The errors of a run directory: each message says what is wrong and what to do."""

from __future__ import annotations

from exumi_jax.cli import ConfigError

__all__ = ["RunDirError", "RunDirLocked", "ResumeMismatch", "NoUsableCheckpoint"]


class RunDirError(Exception):
    """A run directory cannot be used as asked; the message says why and what to do."""


class RunDirLocked(RunDirError, FileExistsError):
    """Another run holds ``run_dir/.lock``."""


class ResumeMismatch(RunDirError, ConfigError):
    """The new config does not fit the run being resumed."""


class NoUsableCheckpoint(RunDirError, FileNotFoundError):
    """``run_dir/checkpoints`` has checkpoints but none of them restores."""
