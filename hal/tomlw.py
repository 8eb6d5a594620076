# SPDX-License-Identifier: MIT
"""A small TOML writer for blobcap's own files (rigs, colour models, configs, take manifests).

The standard library reads TOML (`tomllib`) but does not write it, and no TOML writer is among our
dependencies. This covers what our files hold: tables, nested tables, strings, booleans, integers,
floats (written with ``repr`` so they read back bit-identical), dates and times, and (nested)
arrays of those. ``tomllib.loads(dumps(d)) == d`` for any such `d`, which the tests check.
`load_file` is the reading side every loader shares: a file's TOML or one `ConfigError` line
naming the file and what is wrong with it.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hal.errors import ConfigError

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    if not isinstance(k, str):
        raise TypeError(f"TOML keys must be strings, got {k!r}")
    return k if _BARE_KEY.match(k) else json.dumps(k)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        text = repr(v)
        # TOML needs a digit on each side of the point; repr gives '1e-05' or '3.0', both valid.
        return text
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (_dt.datetime, _dt.date, _dt.time)):
        return v.isoformat()
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):  # numpy scalars and arrays
        return _value(v.tolist())
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML")


def dumps(data: Mapping[str, Any]) -> str:
    """TOML text for `data` (plain keys first, then one ``[table]`` per nested mapping)."""
    lines: list[str] = []
    _emit(data, [], lines)
    return "\n".join(lines).strip("\n") + "\n"


def _emit(table: Mapping[str, Any], path: list[str], lines: list[str]) -> None:
    plain = [(k, v) for k, v in table.items() if not isinstance(v, Mapping)]
    tables = [(k, v) for k, v in table.items() if isinstance(v, Mapping)]
    if path and (plain or not tables):
        if lines:
            lines.append("")
        lines.append("[" + ".".join(_key(p) for p in path) + "]")
    for k, v in plain:
        lines.append(f"{_key(k)} = {_value(v)}")
    for k, v in tables:
        _emit(v, path + [k], lines)


def load_file(path: str | Path, what: str, missing: str = "") -> dict[str, Any]:
    """The TOML table in `path`. Raises ConfigError "`what` PATH: ..." naming what is wrong:
    not found (followed by `missing`, the hint for that case), unreadable, not TOML."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{what} {p}: not found" + (f"; {missing}" if missing else "")) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{what} {p}: cannot read it ({getattr(exc, 'strerror', None) or exc})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} {p}: not valid TOML ({exc})") from exc
