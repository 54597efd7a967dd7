"""Command-line helpers: Hydra/OmegaConf trees bound to validated dataclasses, one entry-point
helper, and the one-line error exit.

Every entry point binds its Hydra config to a dataclass (lerobot style): the dataclass is
registered in Hydra's ConfigStore as the schema of the primary config, so a misspelt key in
a YAML file or on the command line is an error at compose time, and ``__post_init__`` checks
the values. :func:`to_dataclass` turns the composed tree into the dataclass and reports
problems as one :class:`ConfigError` line. :func:`hydra_entry_point` is the whole
boilerplate of an entry point in ``experiments/``:

    main = hydra_entry_point("check_dataset", CheckDatasetConfig, run)
    if __name__ == "__main__":
        main()
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

__all__ = [
    "ConfigError", "Terminated", "sigterm_interrupts", "register_schema", "to_dataclass", "unknown_keys", "run_or_exit",
    "hydra_entry_point",
]  # fmt: skip

T = TypeVar("T")

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"  # the repository's Hydra configs
# libraries whose INFO lines would bury progress bars and results
QUIET_LOGGERS = ("absl", "orbax", "jax", "grain")


class ConfigError(ValueError):
    """A configuration key or value is invalid; the message says which."""


class Terminated(KeyboardInterrupt):
    """The process was asked to stop by SIGTERM (what a cluster scheduler or ``kill`` sends):
    raised where a long job handles it like Ctrl-C, so its ``finally`` blocks run (a pending
    checkpoint is finished, a lock released) before the process ends."""


@contextlib.contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` in the main thread (once: a second
    SIGTERM while the job winds down is ignored, so the cleanup is not cut short). Outside the
    main thread it changes nothing (signal handlers belong to the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired = False

    def handler(signum: int, frame: Any) -> None:
        nonlocal fired
        if fired:
            print("SIGTERM again: still finishing the pending writes", file=sys.stderr)
            return
        fired = True
        raise Terminated(f"terminated by signal {signum} (SIGTERM)")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def register_schema(name: str, node: type, group: str | None = None) -> None:
    """Register dataclass ``node`` under ``name`` (optionally in ``group``) in the ConfigStore."""
    ConfigStore.instance().store(name=name, node=node, group=group)


def unknown_keys(
    cfg: DictConfig | dict[str, Any], schema: DictConfig, prefix: str = ""
) -> list[str]:
    """Dotted keys of ``cfg`` that the structured ``schema`` does not have. Only dataclass
    nodes are checked: a ``dict`` field takes any key. OmegaConf's merge would refuse these
    keys on a plain tree but drops them silently on a tree typed by the same dataclass (what
    Hydra composes, ``+key=value`` included)."""
    if isinstance(cfg, DictConfig):
        items = cfg.items_ex(resolve=False) if not cfg._is_missing() and not cfg._is_none() else []
    elif isinstance(cfg, dict):
        items = cfg.items()
    else:
        return []
    typed = OmegaConf.get_type(schema) not in (dict, None)
    out = []
    for key, value in items:
        where = f"{prefix}{key}"
        try:  # also a field whose value is missing (``???``)
            child = schema._get_node(key)
        except OmegaConfBaseException:  # a struct-mode node refuses unknown keys
            child = None
        if typed and child is None:
            out.append(where)
            continue
        if isinstance(child, DictConfig) and not child._is_missing() and not child._is_none():
            out += unknown_keys(value, child, where + ".")
    return out


def to_dataclass(cfg: DictConfig | dict[str, Any], cls: type[T]) -> T:
    """Merge ``cfg`` onto the schema ``cls`` (unknown keys, ``+key=value`` ones included, and
    wrong types fail) and build it."""
    try:
        schema = OmegaConf.structured(cls)
        if unknown := unknown_keys(cfg, schema):
            raise ConfigError(
                f"invalid {cls.__name__}: unknown key(s) {', '.join(map(repr, unknown))} "
                "(a misspelt name? every key must be in the schema, also with +key=value)"
            )
        merged = OmegaConf.merge(schema, cfg)
        obj = OmegaConf.to_object(merged)
    except OmegaConfBaseException as err:
        msg = str(err).split("\n")[0]
        key = getattr(err, "full_key", None)
        where = f" at key '{key}'" if key else ""
        raise ConfigError(f"invalid {cls.__name__}{where}: {msg}") from err
    except ValueError as err:  # raised by __post_init__ validation
        raise ConfigError(str(err)) from err
    if not isinstance(obj, cls):  # pragma: no cover - OmegaConf contract
        raise ConfigError(f"config did not build a {cls.__name__}")
    return obj


def run_or_exit(
    fn: Callable[[T], Any],
    cfg: DictConfig,
    cls: type[T],
    code: int = 1,
) -> Any:
    """Entry-point body: bind ``cfg`` to ``cls``, call ``fn``; any error ends the process with
    one ``error: ...`` line on stderr naming the cause (the file, key or frame at fault is in
    the message of the project's errors) and exit ``code`` (2 for a bad config value).

    ``HYDRA_FULL_ERROR=1`` re-raises instead, with the traceback.
    """
    try:
        obj = to_dataclass(cfg, cls)
    except ConfigError as err:
        _exit(err, 2)
    try:
        return fn(obj)
    except Terminated as err:
        print(f"error: {err}; what was written is kept (rerun the command to resume)",
              file=sys.stderr)  # fmt: skip
        sys.exit(143)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    except Exception as err:  # noqa: BLE001 - the one place that turns errors into a line
        _exit(err, code)


def hydra_entry_point(
    config_name: str, cls: type[T], fn: Callable[[T], Any], code: int = 1
) -> Callable[[], None]:
    """The ``main()`` of an entry point: Hydra composes ``configs/<config_name>.yaml`` (whose
    defaults list names the schema ``<config_name>_schema``, registered here as ``cls``), and
    :func:`run_or_exit` binds it to ``cls`` and calls ``fn`` (``code``: the exit status of an
    error raised by ``fn``). The loggers of :data:`QUIET_LOGGERS` are kept to warnings."""
    register_schema(f"{config_name}_schema", cls)

    @hydra.main(config_path=str(CONFIG_DIR), config_name=config_name, version_base="1.3")
    def main(cfg: DictConfig) -> None:
        for name in QUIET_LOGGERS:
            logging.getLogger(name).setLevel(logging.WARNING)
        run_or_exit(fn, cfg, cls, code=code)

    return main


def _exit(err: BaseException, code: int) -> None:
    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        raise err
    print(f"error: {error_line(err)}", file=sys.stderr)
    sys.exit(code)


# errors whose message already says what is wrong and where (no type name, no hint needed)
_EXPECTED = (ConfigError, FileNotFoundError, FileExistsError, PermissionError)


def _project_cause(err: BaseException) -> BaseException | None:
    """The first error of this package in ``err``'s chain of causes (``raise ... from``, or
    raised while handling it), e.g. a dataset error re-raised by a data-loader worker pool."""
    seen: set[int] = set()
    cur: BaseException | None = err
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        if _project_error(cur):
            return cur
        cur = cur.__cause__ or cur.__context__
    return None


def error_line(err: BaseException) -> str:
    """One line for an error: its message (the first line; ``KeyError`` without its quotes), and
    for errors of other libraries the exception type and a hint where the traceback is. An
    error of another library caused by one of this package's is told by the latter."""
    if not _project_error(err) and (cause := _project_cause(err)) is not None:
        err = cause
    msg = err.args[0] if isinstance(err, KeyError) and err.args else str(err)
    msg = str(msg).strip()
    lines = [ln for ln in msg.splitlines() if ln.strip()]
    line = lines[0] if lines else type(err).__name__
    if isinstance(err, _EXPECTED) or _project_error(err):
        return line
    return f"{type(err).__name__}: {line} (HYDRA_FULL_ERROR=1 shows the traceback)"


def _project_error(err: BaseException) -> bool:
    """Errors raised by this package carry a message naming the file, key or frame at fault."""
    return type(err).__module__.startswith("exumi_jax")
