"""The effective configuration: YAML files in ``configs/`` validated by pydantic.

One top-level model, ``TreeslamConfig``, composed of one section per package.
Every field has a default, so an empty file (or none) is a working config.
Physical limits are checked by the models (``gt=0`` and friends); a bad value
raises ``ConfigError`` with the key path, never a traceback.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from dbh.config import DbhConfig
from service.config import ServiceConfig
from sim.config import SimConfig
from slam.config import SlamConfig
from treeslam.config_base import SensorConfig, StrictModel
from treeslam.errors import ConfigError


class TreeslamConfig(StrictModel):
    """Everything treeslam can be told; ``configs/default.yaml`` spells out the defaults."""

    sensors: SensorConfig = SensorConfig()
    sim: SimConfig = SimConfig()
    dbh: DbhConfig = DbhConfig()
    slam: SlamConfig = SlamConfig()
    service: ServiceConfig = ServiceConfig()


def _format_validation_error(source: str, exc: ValidationError) -> str:
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"]) or "(top level)"
    more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    value = err.get("input")
    shown = "" if isinstance(value, dict) else f", got {value!r}"
    return f"{source}: {where}: {err['msg']}{shown}{more}"


def config_from_dict(data: dict[str, Any] | None, source: str = "config") -> TreeslamConfig:
    """Validate a plain dict (as parsed from YAML) into a ``TreeslamConfig``."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the top level must be a mapping of sections, got {type(data).__name__}")
    try:
        return TreeslamConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(source, exc)) from None


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> TreeslamConfig:
    """Load a YAML config (or the defaults when ``path`` is None), then apply nested ``overrides``."""
    data: dict[str, Any] = {}
    source = "defaults"
    if path is not None:
        path = Path(path)
        source = str(path)
        if not path.is_file():
            raise ConfigError(f"config file not found: {path}")
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({exc.__class__.__name__}: {exc})") from None
    if overrides:
        data = merge_overrides(data, overrides)
    return config_from_dict(data, source)


def merge_overrides(base: dict, extra: dict) -> dict:
    """Nested dict merge: values of ``extra`` win, sub-mappings merge key by key."""
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_overrides(out[key], value)
        else:
            out[key] = value
    return out


def dump_config(config: TreeslamConfig, folder: str | Path, name: str = "config.yaml") -> Path:
    """Write the effective config into an output folder, so every run says how it was made."""
    path = Path(folder) / name
    path.write_text(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))
    return path
