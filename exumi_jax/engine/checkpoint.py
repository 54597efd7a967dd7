"""Checkpoints with orbax ``CheckpointManager``: train state (model, optimizer, EMA, step,
RNG), the grain iterator, and a JSON record (resolved config, action statistics).

Layout: ``run_dir/checkpoints/<step>/{state,data,meta}``. :meth:`Checkpointer.restore` returns
the newest step that restores (or None when there is none), restoring the iterator in place. A
newer checkpoint that fails to restore is reported, and once an older one has restored it is
moved to ``run_dir/checkpoints_corrupt/<step>`` (never deleted: out of reach of orbax's
retention, and the step number is free for the resumed run's own save).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import grain
import jax
import orbax.checkpoint as ocp

from exumi_jax.engine.errors import NoUsableCheckpoint

__all__ = ["Checkpointer", "CORRUPT_DIR"]

CORRUPT_DIR = "checkpoints_corrupt"


def _one_line(err: BaseException, limit: int = 200) -> str:
    text = (str(err).strip().splitlines() or [""])[0]
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


class Checkpointer:
    def __init__(self, run_dir: str | Path, max_to_keep: int = 3):
        self.run_dir = Path(run_dir).resolve()
        self.dir = self.run_dir / "checkpoints"
        self.manager = ocp.CheckpointManager(
            self.dir, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        )

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def save(self, step: int, state: dict, iterator: Any, meta: dict) -> None:
        self.manager.save(
            int(step),
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state),
                data=grain.checkpoint.CheckpointSave(iterator),
                meta=ocp.args.JsonSave(meta),
            ),
        )

    def restore(
        self,
        abstract_state: dict,
        iterator: Any,
        report: Callable[[str], None] = print,
    ) -> tuple[int, dict, dict] | None:
        """``(step, state, meta)`` of the newest checkpoint that restores, or None when there
        is none. A failing one is reported (one line: step and error) and the next older one
        tried; when one restores, the failed newer ones are moved aside (:data:`CORRUPT_DIR`).
        :class:`NoUsableCheckpoint` when none restores (then nothing is moved)."""
        steps = self.all_steps()[::-1]
        if not steps:
            return None
        target = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_state)
        failed: list[tuple[int, str]] = []
        for i, step in enumerate(steps):
            try:
                out = self.manager.restore(
                    step,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardRestore(target),
                        data=grain.checkpoint.CheckpointRestore(iterator),
                        meta=ocp.args.JsonRestore(),
                    ),
                )
            except Exception as err:  # a corrupt checkpoint: try the one before
                failed.append((step, _one_line(err)))
                then = f"trying checkpoint {steps[i + 1]}" if i + 1 < len(steps) else "none left"
                report(f"checkpoint {self.dir}/{step} does not restore ({failed[-1][1]}); {then}")
                continue
            for bad, _ in failed:
                dest = self.set_aside(bad)
                if dest is not None:
                    report(f"moved the corrupt checkpoint {bad} aside to {dest}")
            return step, out["state"], out["meta"]
        tried = "; ".join(f"{s}: {e}" for s, e in failed)
        raise NoUsableCheckpoint(
            f"no checkpoint in {self.dir} restores ({tried}); nothing was moved: move "
            f"{self.dir} aside to start this run_dir afresh"
        )

    def set_aside(self, step: int) -> Path | None:
        """Move ``checkpoints/<step>`` to ``checkpoints_corrupt/<step>`` (``<step>.1``, ... when
        taken); only process 0 moves. Returns the new path (None on other processes)."""
        if jax.process_index() != 0:
            return None
        src = self.dir / str(step)
        root = self.run_dir / CORRUPT_DIR
        root.mkdir(exist_ok=True)
        dest, n = root / str(step), 1
        while dest.exists():
            dest, n = root / f"{step}.{n}", n + 1
        os.replace(src, dest)
        self.manager.reload()
        return dest

    def latest_meta(self) -> tuple[int, dict] | None:
        """``(step, meta)`` of the newest checkpoint whose meta record reads, or None."""
        for step in self.all_steps()[::-1]:
            try:
                return step, self.read_meta(step)
            except Exception:  # corrupt: restore() reports it
                continue
        return None

    def read_meta(self, step: int | None = None) -> dict:
        step = self.latest_step() if step is None else step
        return self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))[
            "meta"
        ]

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()
