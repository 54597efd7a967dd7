"""The policy table's ledger: the per-episode outcomes of earlier sittings, by cell, so that a
table of a day's compute is filled in sittings of a few hours that do not share their ``out``
(see :mod:`exumi_jax.studies.policy_table`).

The file (e.g. ``docs/results/policy_table_outcomes.csv``) has ``outcomes.csv``'s columns
(:data:`~exumi_jax.studies.policy_table_report.OUTCOME_FIELDS`) plus ``train_s`` (the cell's
policy training seconds, repeated on each of its rows), ``commit`` (the checkout that made
the cell) and ``world`` (the simulator the tasks ran on, :data:`~exumi_jax.sim.tasks.WORLD`;
rows without it are the earlier hand-written world's). A cell is (task, demos, arm, training
seed); a scripted reference is (task, 0, name, -1). One ledger holds one world: outcomes of
another world's tasks are refused, never paired with this one's.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Any

from exumi_jax.studies.policy_table_report import OUTCOME_FIELDS, commit, read_outcomes

__all__ = ["LEDGER_FIELDS", "Cell", "Ledger"]

LEDGER_FIELDS = [*OUTCOME_FIELDS, "train_s", "commit", "world"]
EARLIER_WORLD = "hand-written"  # the world of rows written before the column existed
Cell = tuple[str, int, str, int]  # (task, demos, arm, training seed); scripted: (task, 0, name, -1)


class Ledger:
    """The outcomes of earlier sittings at ``path`` (``""``: none), by cell, in file order; the
    rows of each cell carry its ``train_s``, ``commit`` and ``world``, which must be ``world``."""

    def __init__(self, path: str, world: str) -> None:
        self.path = Path(path) if path else None
        self.world = world
        self.cells: dict[Cell, list[dict[str, Any]]] = {}
        if self.path is not None and self.path.is_file():
            try:
                rows = read_outcomes(self.path)
            except (KeyError, ValueError) as err:
                raise ValueError(f"ledger {self.path}: not an outcomes file ({err})") from err
            worlds = sorted({r.get("world") or EARLIER_WORLD for r in rows})
            if worlds and worlds != [world]:
                raise ValueError(
                    f"ledger {self.path}: holds outcomes of the {', '.join(worlds)} world, the "
                    f"tasks run on the {world} world now: give another ledger= (a new file)"
                )
            for r in rows:
                r["train_s"] = float(r.get("train_s") or 0.0)
                key = (r["task"], r["demos"], r["arm"], r["seed"])
                self.cells.setdefault(key, []).append(r)

    def get(self, cell: Cell, episode_seeds: range) -> list[dict[str, Any]] | None:
        """The rows of ``cell`` (None: not in the ledger); refuses a cell evaluated on other
        episodes than ``episode_seeds``, which would break the pairing."""
        rows = self.cells.get(cell)
        if rows is None:
            return None
        got = sorted(r["episode_seed"] for r in rows)
        if got != list(episode_seeds):
            raise ValueError(
                f"ledger {self.path}: cell {cell} holds episode seeds {got[0]}..{got[-1]} "
                f"({len(got)} rows), this table evaluates {episode_seeds.start}.."
                f"{episode_seeds.stop - 1} ({len(episode_seeds)}): use the ledger's eval_seed "
                "and episodes, or another ledger"
            )
        return rows

    def add(self, cell: Cell, rows: list[dict[str, Any]], train_s: float) -> None:
        """Record ``cell``'s outcome rows and rewrite the file (staged: a temporary file beside
        it, then an atomic replace)."""
        sha = commit().replace(" with uncommitted changes", "+changes").replace("`", "")
        self.cells[cell] = [
            {**r, "train_s": round(train_s, 1), "commit": sha, "world": self.world} for r in rows
        ]
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=LEDGER_FIELDS)
            w.writeheader()
            for cell_rows in self.cells.values():
                w.writerows(cell_rows)
        os.replace(tmp, self.path)

    def outcomes(self) -> tuple[list[dict[str, Any]], dict[tuple[str, int, str], float]]:
        """Every cell's outcome rows (``outcomes.csv``'s columns) and the training seconds per
        (task, demos, arm), summed over the seeds."""
        rows, wall = [], {}
        for (task, n, arm, _), cell_rows in self.cells.items():
            rows += [{k: r[k] for k in OUTCOME_FIELDS} for r in cell_rows]
            wall[(task, n, arm)] = wall.get((task, n, arm), 0.0) + cell_rows[0]["train_s"]
        return rows, wall

    def commits(self) -> list[str]:
        return list(
            dict.fromkeys(r[0]["commit"] for r in self.cells.values() if r[0].get("commit"))
        )
