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

import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

__all__ = ["ConfigError", "register_schema", "to_dataclass", "run_or_exit", "hydra_entry_point"]

T = TypeVar("T")

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"  # the repository's Hydra configs
# libraries whose INFO lines would bury progress bars and results
QUIET_LOGGERS = ("absl", "orbax", "jax", "grain")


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
