"""Validated configs: Hydra/OmegaConf trees bound to dataclasses.

Every entry point binds its Hydra config to a dataclass (lerobot style): the dataclass is
registered in Hydra's ConfigStore as the schema of the primary config, so a misspelt key in
a YAML file or on the command line is an error at compose time, and ``__post_init__`` checks
the values. :func:`to_dataclass` turns the composed tree into the dataclass and reports
problems as one :class:`ConfigError` line.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Any, TypeVar

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

__all__ = ["ConfigError", "register_schema", "to_dataclass", "run_or_exit"]

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration key or value is invalid; the message says which."""


def register_schema(name: str, node: type, group: str | None = None) -> None:
    """Register dataclass ``node`` under ``name`` (optionally in ``group``) in the ConfigStore."""
    ConfigStore.instance().store(name=name, node=node, group=group)


def to_dataclass(cfg: DictConfig | dict[str, Any], cls: type[T]) -> T:
    """Merge ``cfg`` onto the schema ``cls`` (unknown keys and wrong types fail) and build it."""
    try:
        schema = OmegaConf.structured(cls)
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
    errors: tuple[type[BaseException], ...] = (),
    code: int = 1,
) -> Any:
    """Entry-point body: bind ``cfg`` to ``cls``, call ``fn``; any error ends the process with
    one ``error: ...`` line on stderr naming the cause (the file, key or frame at fault is in
    the message of the project's errors) and exit ``code`` (2 for a bad config value).

    ``HYDRA_FULL_ERROR=1`` re-raises instead, with the traceback. ``errors`` is kept for
    callers that list what they expect; every exception is reported the same way.
    """
    del errors
    try:
        obj = to_dataclass(cfg, cls)
    except ConfigError as err:
        _exit(err, 2)
    try:
        return fn(obj)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    except Exception as err:  # noqa: BLE001 - the one place that turns errors into a line
        _exit(err, code)


def _exit(err: BaseException, code: int) -> None:
    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        raise err
    print(f"error: {error_line(err)}", file=sys.stderr)
    sys.exit(code)


# errors whose message already says what is wrong and where (no type name, no hint needed)
_EXPECTED = (ConfigError, FileNotFoundError, FileExistsError, PermissionError)


def error_line(err: BaseException) -> str:
    """One line for an error: its message (the first line; ``KeyError`` without its quotes), and
    for errors of other libraries the exception type and a hint where the traceback is."""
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
