# SPDX-License-Identifier: MIT
"""TOML tables to frozen dataclasses and back: the one loader blobcap's file formats share.

    cfg = from_table(HostConfig, tomlw.load_file(path, "host config"), f"host config {path}", base=path.parent)
    text = tomlw.dumps(to_table(cfg))          # the effective configuration, loadable again

`from_table` reads the dataclass's own fields and type hints, so a format is its dataclass: a
key per field, a sub-table per nested dataclass, a field's default when the key is absent. What
is wrong is named with the file and the dotted key, one line (`ConfigError`):

    host config studio.toml: pipeline.fusion: unknown key 'methd' (did you mean 'method'?)
    host config studio.toml: console.address: expected a string, got 8080
    host config studio.toml: pipeline.fusion.method: 'foo' is not one of paper, lsq
    host config studio.toml: rig: missing (no default: the rig calibration TOML)

Types understood: bool, int, float (an integer is taken), str, Path (relative ones are
resolved against `base`, the file's folder, so a config means the same from any working
folder), Enum subclasses (by value), Literal choices, ``X | None`` (absent means None unless
the field has another default; TOML has no null), ``tuple[X, ...]`` and fixed tuples (arrays),
``dict[str, X]`` (tables), nested dataclasses (tables) and ``np.ndarray`` (an array of
numbers, float64; a field's ``shape`` metadata fixes it). A field's metadata also gives a TOML
key other than its name, a ``read`` function for a file form its type does not say, and a
``rest`` table for the keys of a format that is not ours (`from_table`). TOML has no null: a field that is
None where its default is not is listed in the table's ``none`` array (``none = ["deadline_ms"]``),
which `to_table` writes and `from_table` reads. A `ValueError` from the dataclass's
own checks (``__post_init__``) becomes the same one-line error, at the table it came from, or
at the key its message begins with (``"gain: must be > 0"`` is ``inner.gain: must be > 0``).
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import os
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from hal.errors import ConfigError

__all__ = ["from_table", "to_table", "check_keys", "describe"]

T = TypeVar("T")

_NONE = type(None)


def _dotted(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _shown(value: Any, limit: int = 40) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def check_keys(table: Mapping[str, Any], known: typing.Iterable[str], source: str, path: str = "") -> None:
    """ConfigError naming the first key of `table` not in `known` (with the nearest known one)."""
    names = list(known)
    for key in table:
        if key not in names:
            near = difflib.get_close_matches(str(key), names, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else f" (known: {', '.join(names) or 'none'})"
            where = f"{source}: {path}: " if path else f"{source}: "
            raise ConfigError(f"{where}unknown key {key!r}{hint}")


def describe(tp: Any) -> str:
    """What a value of type `tp` is, in words, for error messages."""
    origin = typing.get_origin(tp)
    if tp is bool:
        return "true or false"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str:
        return "a string"
    if tp is Path:
        return "a path (string)"
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return "one of " + ", ".join(str(m.value) for m in tp)
    if origin is typing.Literal:
        return "one of " + ", ".join(str(a) for a in typing.get_args(tp))
    if origin in (types.UnionType, typing.Union):
        args = [a for a in typing.get_args(tp) if a is not _NONE]
        if float in args and int in args:   # an integer is a number: "a number", not "an integer or a number"
            args.remove(int)
        return " or ".join(describe(a) for a in args)
    if origin is tuple:
        return "an array"
    if origin in (dict, Mapping) or (isinstance(tp, type) and dataclasses.is_dataclass(tp)):
        return "a table"
    if _is_ndarray(tp):
        return "an array of numbers"
    return getattr(tp, "__name__", str(tp))


def _is_ndarray(tp: Any) -> bool:
    return getattr(tp, "__name__", "") == "ndarray" and getattr(tp, "__module__", "") == "numpy"


def _all_numbers(value: Any) -> bool:
    if isinstance(value, list):
        return all(_all_numbers(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _convert(value: Any, tp: Any, source: str, path: str, base: Path | None) -> Any:
    """`value` (from TOML) as type `tp`, or ConfigError "`source`: `path`: ..."."""
    def wrong() -> ConfigError:
        return ConfigError(f"{source}: {path}: expected {describe(tp)}, got {_shown(value)}")

    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (types.UnionType, typing.Union):
        options = [a for a in typing.get_args(tp) if a is not _NONE]
        errors = []
        for option in options:
            try:
                return _convert(value, option, source, path, base)
            except ConfigError as exc:
                errors.append(exc)
        if len(errors) == 1:
            raise errors[0]
        raise wrong()
    if tp is bool:
        if not isinstance(value, bool):
            raise wrong()
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise wrong()
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise wrong()
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise wrong()
        return value
    if tp is Path:
        if not isinstance(value, str) or not value:
            raise wrong()
        if "\0" in value:           # it would fail only when the file is opened, far from here
            raise ConfigError(f"{source}: {path}: {_shown(value)} holds a NUL byte; give a file path")
        try:
            p = Path(value).expanduser()
        except RuntimeError:        # ~user of no user
            raise ConfigError(f"{source}: {path}: {_shown(value)}: no such user's home directory; "
                              f"give a full path") from None
        # Normalised: a config's "../rigs/r.toml" prints as the folder it names.
        return p if p.is_absolute() or base is None else Path(os.path.normpath(base / p))
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        for member in tp:
            if value == member.value:
                return member
        raise ConfigError(f"{source}: {path}: {_shown(value)} is not one of "
                          f"{', '.join(str(m.value) for m in tp)}")
    if origin is typing.Literal:
        choices = typing.get_args(tp)
        if value not in choices or isinstance(value, bool) != any(isinstance(c, bool) for c in choices):
            raise ConfigError(f"{source}: {path}: {_shown(value)} is not one of {', '.join(map(str, choices))}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise wrong()
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], source, f"{path}[{i}]", base) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{source}: {path}: expected an array of {len(args)}, got {len(value)} items")
        return tuple(_convert(v, a, source, f"{path}[{i}]", base) for i, (v, a) in enumerate(zip(value, args)))
    if origin in (dict, Mapping):
        key_t, value_t = typing.get_args(tp) or (str, Any)
        if not isinstance(value, Mapping):
            raise wrong()
        return {k: _convert(v, value_t, source, _dotted(path, k), base) for k, v in value.items()}
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise wrong()
        return from_table(tp, value, source, path=path, base=base)
    if _is_ndarray(tp):       # a (nested) array of numbers, float64; its shape is the field's "shape"
        import numpy as np

        if not isinstance(value, list) or not _all_numbers(value):
            raise wrong()
        try:
            return np.array(value, dtype=np.float64)
        except (ValueError, OverflowError):           # ragged, or an integer beyond a float
            raise ConfigError(f"{source}: {path}: expected a rectangular array of numbers, got {_shown(value)}") from None
    raise TypeError(f"hal.config cannot read a field of type {tp!r} ({path})")


def _key_of(f: dataclasses.Field) -> str:
    """The TOML key of field `f`: its name, or ``metadata["key"]`` when the file says it otherwise."""
    return f.metadata.get("key", f.name)


def _field(f: dataclasses.Field, value: Any, tp: Any, source: str, key: str, base: Path | None) -> Any:
    """One field's value from the file: through its ``read`` function when it has one, else by
    its type; an array of a given ``shape`` checked for it."""
    read = f.metadata.get("read")
    if read is not None:
        try:
            return read(value)
        except (ValueError, TypeError, OverflowError) as exc:
            raise ConfigError(f"{source}: {key}: {exc}") from None
    out = _convert(value, tp, source, key, base)
    shape = f.metadata.get("shape")
    if shape is not None and out is not None and (
            len(out.shape) != len(shape) or any(n is not None and n != m for n, m in zip(shape, out.shape))):
        want = "a list" if shape == (None,) else "an array " + "×".join("N" if n is None else str(n) for n in shape)
        raise ConfigError(f"{source}: {key}: expected {want} of numbers, got {_shown(value)}")
    return out


def _located(source: str, path: str, message: str, keys: typing.Iterable[str]) -> str:
    """A dataclass check's message at its table; one that begins with a key of the table
    (``"gain: must be > 0"``, ``"servos[2].id: ..."``) at that dotted key."""
    head = message.split(": ", 1)[0]
    if any(head == k or head.startswith((f"{k}.", f"{k}[")) for k in keys):
        return f"{source}: {_dotted(path, message)}"
    return f"{source}: {path}: {message}" if path else f"{source}: {message}"


def from_table(cls: type[T], table: Mapping[str, Any], source: str, /, *, path: str = "",
               base: Path | None = None, default: Any = None, **given: Any) -> T:
    """An instance of dataclass `cls` from the TOML `table`; `given` supplies fields the caller
    builds itself (they are not read from the table). `source` names the file in every error
    ("edge config cam0.toml"), `path` is the table's dotted key within it, `base` the folder
    relative paths are resolved against. `default`: an instance of `cls` whose values the keys
    the table leaves out keep (None: the fields' own defaults).

    A sub-table keeps, for the keys it leaves out, the values of the field's default, not its
    class's: a host config's ``[pipeline]`` that sets only ``height_m`` is the live pipeline
    with that height (before, it was `PipelineConfig`'s own defaults, which fuse every estimator
    side by side: a file that set the height also slowed every pose).

    A field's ``metadata`` can say more than its type: ``key`` (its TOML key, when that is not
    the field's name), ``read`` (a function from the TOML value to the field's, for a file form
    the type does not say; its ValueError is the error at that key), ``shape`` (of an
    ``np.ndarray`` field, None for any length), ``rest`` (on a dict field: the table's keys no
    other field reads are kept there instead of refused, for formats that are not ours), ``doc``
    (said when the key is missing)."""
    if not isinstance(table, Mapping):
        where = f"{source}: {path}: " if path else f"{source}: "
        raise ConfigError(f"{where}expected a table, got {_shown(table)}")
    hints = typing.get_type_hints(cls)
    fields = [f for f in dataclasses.fields(cls) if f.init and f.name not in given]
    rest = next((f for f in fields if f.metadata.get("rest")), None)
    by_key = {_key_of(f): f for f in fields if f is not rest}
    names = list(by_key)
    nullable = "none" not in names and rest is None
    if rest is None:
        check_keys(table, [*names, "none"] if nullable else names, source, path)
    values: dict[str, Any] = dict(given)
    nulled = table.get("none", []) if nullable else []
    if not isinstance(nulled, list) or not all(isinstance(n, str) for n in nulled):
        raise ConfigError(f"{source}: {_dotted(path, 'none')}: expected an array of key names, got {_shown(nulled)}")
    for name in nulled:
        if name not in names or _NONE not in typing.get_args(hints[by_key[name].name]):
            raise ConfigError(f"{source}: {_dotted(path, 'none')}: {name!r} is not a key that can be none")
        if name in table:
            raise ConfigError(f"{source}: {_dotted(path, name)}: both given and listed in none")
        values[by_key[name].name] = None
    for name, f in by_key.items():
        key = _dotted(path, name)
        if name in nulled:
            continue
        if name in table:
            inner = _default_of(f, default)
            if (dataclasses.is_dataclass(inner) and not isinstance(inner, type) and isinstance(table[name], Mapping)
                    and not f.metadata.get("read") and hints[f.name] is type(inner)):
                values[f.name] = from_table(type(inner), table[name], source, path=key, base=base, default=inner)
            else:
                values[f.name] = _field(f, table[name], hints[f.name], source, key, base)
        elif default is not None:
            values[f.name] = getattr(default, f.name)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            what = f.metadata.get("doc") if f.metadata else None
            raise ConfigError(f"{source}: {key}: missing" + (f" ({what})" if what else ""))
    if rest is not None:
        values[rest.name] = {k: v for k, v in table.items() if k not in by_key}
    try:
        return cls(**values)
    except (ValueError, TypeError) as exc:
        raise ConfigError(_located(source, path, str(exc), [*names, *given])) from None


def _default_of(f: dataclasses.Field, default: Any) -> Any:
    """The value field `f` takes when its key is left out: the given default instance's, else
    the field's own default (None when it has none)."""
    if default is not None:
        return getattr(default, f.name)
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None if f.default is dataclasses.MISSING else f.default


def to_table(obj: Any) -> Any:
    """The TOML-ready form of a dataclass instance (a dict; None fields left out, or listed in
    ``none`` when their default is not None; enums by value, paths as strings, tuples as
    arrays): ``from_table(type(x), to_table(x), ...) == x`` for the fields `from_table` reads."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out, nulled = {}, []
        for f in dataclasses.fields(obj):
            if not f.init:
                continue
            value = to_table(getattr(obj, f.name))
            if f.metadata.get("rest"):
                out.update(value or {})
            elif value is not None:
                out[_key_of(f)] = value
            elif f.default is not None:       # None where the default is something: say so
                nulled.append(f.name)
        if nulled:
            out["none"] = nulled
        return out
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (tuple, list)):
        return [to_table(v) for v in obj]
    if _is_ndarray(type(obj)):
        return obj.tolist()
    if isinstance(obj, Mapping):
        return {str(k): to_table(v) for k, v in obj.items() if v is not None}
    return obj
