"""RunConfig: everything that decides a run's outputs, resolved once and written to ``RUN/config.json``.

Precedence, lowest first: built-in defaults (below, and each adapter's ``OPTIONS``) < ``configs/<source>.toml``
< ``--config FILE`` < each ``--set key=value`` in order. Keys are dotted (``shard.depth_precision``,
``synthetic.seed``); an unknown key, a value of the wrong type, or a value outside its allowed set fails at once
with a message naming the key and what is allowed.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from curate.codecs import DEPTH_PRECISIONS, RGB_FORMATS, ZIP_LEVEL
from curate.sample import LABEL_TYPES

BASE_DEFAULTS: dict[str, Any] = {
    "source.root": "",
    "source.label_type": "synthetic",
    "source.metric": True,
    "source.domain": "",
    "source.notes": "",
    "source.max_file_bytes": 1 << 30,
    "source.max_pixels": 100_000_000,
    "source.follow_symlinks": False,
    "run.units_per_task": 4,
    "run.thumbnails": True,
    "shard.max_bytes": 512_000_000,
    "shard.rgb_format": "jpg",
    "shard.jpeg_quality": 95,
    "shard.depth_precision": "half",
    "shard.depth_zip_level": ZIP_LEVEL,
    "shard.store_dropped": False,
}
CHOICES: dict[str, tuple[str, ...]] = {
    "source.label_type": LABEL_TYPES,
    "shard.rgb_format": RGB_FORMATS,
    "shard.depth_precision": DEPTH_PRECISIONS,
}
POSITIVE_INTS = ("run.units_per_task", "shard.max_bytes", "shard.jpeg_quality", "source.max_file_bytes",
                 "source.max_pixels")
INT_RANGES = {"shard.jpeg_quality": (1, 100), "shard.depth_zip_level": (1, 12)}
# Knobs that change how a run goes, not what it writes: left out of the config hash.
NOT_HASHED = ("workers", "strict", "out", "executor", "address")
EXECUTORS = ("local", "ray")


class ConfigError(ValueError):
    """A bad key or value; the message names the key and what is allowed."""


@dataclass(frozen=True)
class RunConfig:
    source: str
    out: str
    root: str = ""
    limit: int | None = None
    workers: int = 1
    strict: bool = False
    values: dict[str, Any] = field(default_factory=dict)
    executor: str = "local"
    address: str | None = None

    def section(self, name: str) -> dict[str, Any]:
        """The keys under ``name.`` with the prefix removed."""
        prefix = name + "."
        return {k[len(prefix):]: v for k, v in self.values.items() if k.startswith(prefix)}

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.source, "out": self.out, "root": self.root, "limit": self.limit,
            "workers": self.workers, "strict": self.strict, "values": dict(sorted(self.values.items())),
            "executor": self.executor, "address": self.address,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunConfig:
        return cls(**data)

    def hash(self) -> str:
        """sha256 of everything that decides the outputs (not workers, strictness or the output path)."""
        content = {k: v for k, v in self.to_dict().items() if k not in NOT_HASHED}
        return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


def schema_for(adapter) -> dict[str, Any]:
    """Every allowed key with its default: the base keys, the adapter's options, the filters' thresholds."""
    import filters

    schema = dict(BASE_DEFAULTS)
    schema.update({f"{adapter.NAME}.{k}": v for k, v in adapter.OPTIONS.items()})
    schema.update(filters.THRESHOLDS)
    return schema


def choices() -> dict[str, tuple[str, ...]]:
    """Allowed values of the keys that have a fixed set (list keys: allowed elements)."""
    import filters

    return {**CHOICES, **filters.CHOICES}


def source_defaults_file(name: str) -> dict[str, Any]:
    """The flattened ``configs/<name>.toml`` shipped with the project ({} when there is none)."""
    path = resources.files("configs").joinpath(f"{name}.toml")
    if not path.is_file():
        return {}
    return flatten(tomllib.loads(path.read_text()))


def flatten(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested TOML tables → dotted keys."""
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, dotted + "."))
        else:
            flat[dotted] = value
    return flat


def resolve(
    source: str,
    out: str,
    *,
    root: str | None = None,
    limit: int | None = None,
    workers: int = 1,
    strict: bool = False,
    config_file: str | None = None,
    sets: tuple[str, ...] | list[str] = (),
    executor: str = "local",
    address: str | None = None,
) -> RunConfig:
    """Build the RunConfig for one run, applying the layers in precedence order."""
    import adapters

    adapter = adapters.get(source)
    schema = schema_for(adapter)
    values = dict(schema)
    _apply(values, schema, source_defaults_file(adapter.NAME), f"configs/{adapter.NAME}.toml")
    if config_file:
        try:
            layer = flatten(tomllib.loads(Path(config_file).read_text()))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"--config {config_file}: {exc}") from exc
        _apply(values, schema, layer, config_file)
    for item in sets:
        key, sep, text = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: expected key=value")
        key = key.strip()
        _check_known(key, schema, "--set")
        _apply(values, schema, {key: parse_value(key, text.strip(), schema[key])}, "--set")
    if hasattr(adapter, "validate_options"):
        try:
            adapter.validate_options(RunConfig(source, out, values=values).section(adapter.NAME))
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    if not out:
        raise ConfigError("--out is empty: name the run directory (an empty path would mean the current folder)")
    if limit is not None and limit <= 0:
        raise ConfigError(f"--limit must be a positive number of samples, got {limit}")
    if workers <= 0:
        raise ConfigError(f"--workers must be ≥ 1, got {workers}")
    if executor not in EXECUTORS:
        raise ConfigError(f"--executor {executor!r}: choose one of {', '.join(EXECUTORS)}")
    resolved_root = root if root is not None else values["source.root"]
    return RunConfig(source, out, resolved_root, limit, workers, strict, values, executor, address)


def _check_known(key: str, schema: dict[str, Any], origin: str) -> None:
    if key in schema:
        return
    near = difflib.get_close_matches(key, schema, n=3)
    hint = f" Did you mean {', '.join(near)}?" if near else ""
    raise ConfigError(f"{origin}: unknown key {key!r}.{hint} Allowed keys: {', '.join(sorted(schema))}")


def _apply(values: dict[str, Any], schema: dict[str, Any], layer: dict[str, Any], origin: str) -> None:
    for key, value in layer.items():
        _check_known(key, schema, origin)
        values[key] = check_value(key, value, schema[key], origin)


def check_value(key: str, value: Any, default: Any, origin: str = "config") -> Any:
    """Type-check ``value`` against the default's type (an int is accepted for a float)."""
    expected = type(default)
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if expected is list and isinstance(value, tuple):
        value = list(value)
    if not isinstance(value, expected) or (expected is int and isinstance(value, bool)):
        raise ConfigError(f"{origin}: {key} must be {expected.__name__}, got {value!r}")
    if expected is list and default and all(isinstance(d, float) for d in default):
        value = [float(v) for v in value]
    allowed = choices().get(key)
    if allowed is not None:
        bad = [v for v in (value if isinstance(value, list) else [value]) if v not in allowed]
        if bad:
            raise ConfigError(f"{origin}: {key} = {value!r}: {bad[0]!r} is not allowed; "
                              f"choose from {', '.join(allowed)}")
    if key in POSITIVE_INTS and value <= 0:
        raise ConfigError(f"{origin}: {key} must be positive, got {value}")
    if key in INT_RANGES and not INT_RANGES[key][0] <= value <= INT_RANGES[key][1]:
        raise ConfigError(f"{origin}: {key} must be in {INT_RANGES[key][0]}…{INT_RANGES[key][1]}, got {value}")
    numbers = value if isinstance(value, list) else [value]
    if any(isinstance(v, float) and not math.isfinite(v) for v in numbers) and not key.endswith(".range"):
        raise ConfigError(f"{origin}: {key} = {value!r}: must be a finite number (NaN would disable the check)")
    if key.endswith(".range"):
        _check_range(key, value, origin)
    return value


def _check_range(key: str, value: list, origin: str) -> None:
    """A ``[low, high]`` range: two numbers, not NaN, low < high (an inverted range would drop everything)."""
    if len(value) != 2 or any(math.isnan(v) for v in value):
        raise ConfigError(f"{origin}: {key} must be [low, high], got {value!r}")
    if not value[0] < value[1]:
        raise ConfigError(f"{origin}: {key} = {value!r}: low must be below high (an inverted range drops every "
                          "sample)")


def parse_value(key: str, text: str, default: Any) -> Any:
    """Parse a ``--set`` string into the default's type: true/false, numbers, comma lists, or JSON."""
    try:
        if isinstance(default, bool):
            lowered = text.lower()
            if lowered in ("true", "1", "yes", "on"):
                return True
            if lowered in ("false", "0", "no", "off"):
                return False
            raise ValueError
        if isinstance(default, int):
            return int(text)
        if isinstance(default, float):
            return float(text)
        if isinstance(default, list):
            if text.startswith("["):
                return json.loads(text)
            items = [t.strip() for t in text.split(",") if t.strip()]
            if default and isinstance(default[0], (int, float)):
                return [type(default[0])(float(t)) if isinstance(default[0], float) else int(t) for t in items]
            return items
        return text
    except (ValueError, json.JSONDecodeError):
        raise ConfigError(f"--set {key}={text!r}: expected {type(default).__name__}") from None
