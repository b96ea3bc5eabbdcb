"""Strict reading of the testbed's TOML files (maneuvers, aircraft pilot settings, studies).

Every problem is a :class:`ConfigError` that names the file, the dotted key and what was
expected, e.g. ``maneuvers/x.toml: initial.altitude_m: expected a number, got 'high'``.
"""
from __future__ import annotations

import difflib
import math
import tomllib
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A configuration file is missing, unreadable or holds a wrong key or value."""

    def __init__(self, source: str, key: str, problem: str):
        self.source, self.key, self.problem = str(source), key, problem
        where = f"{self.source}: {key}: " if key else f"{self.source}: "
        super().__init__(where + problem)


def load_toml(path: str | Path) -> tuple[dict, str]:
    """Parse a TOML file; returns (table, text).  Errors name the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(path, "", f"cannot read file ({exc.strerror or exc})") from exc
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "", f"not valid TOML ({exc})") from exc


_TYPE_NAMES = {float: "a number", int: "an integer", str: "a string", bool: "true or false",
               dict: "a table", list: "an array"}


def _plain(value):
    """A value given from Python (a dict config in a notebook) as TOML would give it: numpy
    scalars as int / float / bool / str, tuples and 1-D arrays as lists (``np.array(names)``,
    ``np.float32(1e-6)`` and ``np.int64(50)`` were refused as "expected an array, got array(...)")."""
    try:
        import numpy as np
    except ImportError:                 # pragma: no cover - numpy is a dependency
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray) and value.ndim == 1:
        return [v.item() if isinstance(v, np.generic) else v for v in value]
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


class Table:
    """A view of one TOML table that hands out typed values and refuses unknown keys.

    Use ``t.get(key, float)`` for each key, then ``t.done()`` to refuse any key not asked for.
    """

    def __init__(self, data: dict, source: str | Path, prefix: str = ""):
        if not isinstance(data, dict):
            raise ConfigError(source, prefix, f"expected a table, got {type(data).__name__}")
        self.data, self.source, self.prefix = data, str(source), prefix
        self._seen: set[str] = set()
        self._known: set[str] = set()     # optional keys asked about with has()

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def has(self, name: str) -> bool:
        """Whether optional key ``name`` is present (it then counts as a known key)."""
        self._known.add(name)
        return name in self.data

    def _misspelt(self, name: str) -> str:
        """A hint naming a key of the table that looks like a misspelling of ``name``."""
        others = [k for k in self.data if k not in self._seen and k not in self._known]
        close = difflib.get_close_matches(name, others, n=1, cutoff=0.6)
        return f" (the table has {close[0]!r}: a misspelling of {name!r}?)" if close else ""

    def get(self, name: str, kind: type, default: Any = ..., *, choices=None,
            minimum: float | None = None, maximum: float | None = None,
            positive: bool = False) -> Any:
        """Value of ``name`` checked against ``kind`` (int accepted where float is asked)."""
        self._seen.add(name)
        if name not in self.data:
            if default is ...:
                raise ConfigError(self.source, self.key(name), f"missing; expected {_TYPE_NAMES.get(kind, kind.__name__)}"
                                  f"{self._misspelt(name)}")
            return default
        value = _plain(self.data[name])
        ok = isinstance(value, kind) and not (kind in (int, float) and isinstance(value, bool))
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value, ok = float(value), True
        if not ok:
            raise ConfigError(self.source, self.key(name),
                              f"expected {_TYPE_NAMES.get(kind, kind.__name__)}, got {value!r}")
        if kind is float and not math.isfinite(value):      # TOML has inf and nan
            raise ConfigError(self.source, self.key(name), f"expected a finite number, got {value!r}")
        if choices is not None and value not in choices:
            raise ConfigError(self.source, self.key(name), f"expected one of {sorted(choices)}, got {value!r}")
        if positive and not value > 0:
            raise ConfigError(self.source, self.key(name), f"expected a positive value, got {value!r}")
        if minimum is not None and value < minimum:
            raise ConfigError(self.source, self.key(name), f"expected a value >= {minimum}, got {value!r}")
        if maximum is not None and value > maximum:
            raise ConfigError(self.source, self.key(name), f"expected a value <= {maximum}, got {value!r}")
        return value

    def table(self, name: str, default: Any = ...) -> "Table":
        """Sub-table ``name`` as a :class:`Table` (an empty one when absent and default={})."""
        raw = self.get(name, dict, default)
        return Table(raw, self.source, self.key(name))

    def tables(self, name: str) -> list["Table"]:
        """Array of tables ``name`` (``[[name]]``), empty when absent."""
        raw = self.get(name, list, [])
        out = []
        for i, item in enumerate(raw):
            if not isinstance(item, dict):
                raise ConfigError(self.source, f"{self.key(name)}[{i}]", f"expected a table, got {item!r}")
            out.append(Table(item, self.source, f"{self.key(name)}[{i}]"))
        return out

    def done(self) -> None:
        """Refuse every key that was not asked for (a typo must not be silently ignored)."""
        known = self._seen | self._known
        unknown = sorted(set(self.data) - known)
        if unknown:
            close = difflib.get_close_matches(unknown[0], sorted(known), n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(self.source, self.key(unknown[0]),
                              f"unknown key{hint}; expected one of {sorted(known)}")
