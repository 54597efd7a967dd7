"""Validated configs: Hydra/OmegaConf trees bound to dataclasses.

Every entry point binds its Hydra config to a dataclass (lerobot style): the dataclass is
registered in Hydra's ConfigStore as the schema of the primary config, so a misspelt key in
a YAML file or on the command line is an error at compose time, and ``__post_init__`` checks
the values. :func:`to_dataclass` turns the composed tree into the dataclass and reports
problems as one :class:`ConfigError` line.
"""

from __future__ import annotations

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
    """Entry-point body: bind ``cfg`` to ``cls``, call ``fn``; a ConfigError or one of
    ``errors`` ends the process with a one-line ``error: ...`` on stderr and exit ``code``."""
    try:
        return fn(to_dataclass(cfg, cls))
    except (ConfigError, *errors) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(code)
