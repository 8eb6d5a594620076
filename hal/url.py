# SPDX-License-Identifier: MIT
"""The one device-URL grammar: ``scheme://target?option=value&option=value``.

Every device blobcap opens is named by such a string: ``sim://?camera=2&motion=exercise``,
``v4l2:///dev/video0?width=640&fps=30``, ``replay://take/cam0?rate=max``, ``udp://10.0.0.2:5005``.
The target is everything between ``://`` and ``?`` (netloc and path joined, as pyserial's
``alt://`` does), so ``v4l2:///dev/video0`` has the target ``/dev/video0``.

Each backend declares its options once, as a `Scheme`: names, types, defaults, choices and one
line of help. That declaration is both the validator and the text of every error message, so the
documentation and the errors cannot drift apart. An unknown scheme, an unknown option, a repeated
option or a value of the wrong type raises `BadURL` with the expected form and the valid options;
an unknown option is one line naming the URL, the option and the nearest known one::

    camera sim://?camra=0: unknown option 'camra' (did you mean 'camera'?)
"""

from __future__ import annotations

import difflib
import urllib.parse
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from hal.errors import BadURL

_TRUE = {"1", "on", "true", "yes"}
_FALSE = {"0", "off", "false", "no"}


@dataclass(frozen=True)
class Opt:
    """One URL option: its type (int, float, str or bool), default, allowed values and help."""

    type: type
    default: Any = None
    help: str = ""
    choices: tuple[Any, ...] = ()
    min: float | None = None
    max: float | None = None

    def placeholder(self) -> str:
        if self.choices:
            return "|".join(_show(c) for c in self.choices)
        if self.type is bool:
            return "0|1"
        return {int: "INT", float: "NUM", str: "TEXT"}.get(self.type, "VALUE")

    def convert(self, name: str, text: str) -> Any:
        """Turn the option's text into a value, or raise ValueError saying why not."""
        if self.type is bool:
            low = text.lower()
            if low in _TRUE:
                value: Any = True
            elif low in _FALSE:
                value = False
            else:
                raise ValueError(f"{name}={text!r} is not one of 0|1|on|off")
        elif self.type is int:
            try:
                value = int(text, 0)
            except ValueError:
                raise ValueError(f"{name}={text!r} is not an integer") from None
        elif self.type is float:
            try:
                value = float(text)
            except ValueError:
                raise ValueError(f"{name}={text!r} is not a number") from None
            if value != value or value in (float("inf"), float("-inf")):
                raise ValueError(f"{name}={text!r} is not a finite number")
        else:
            value = text
        if self.choices and value not in self.choices:
            raise ValueError(f"{name}={text!r} is not one of {self.placeholder()}")
        if self.min is not None and value < self.min:
            raise ValueError(f"{name}={text!r} is below the minimum {_show(self.min)}")
        if self.max is not None and value > self.max:
            raise ValueError(f"{name}={text!r} is above the maximum {_show(self.max)}")
        return value


def _show(value: Any) -> str:
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return str(value)


@dataclass(frozen=True)
class Scheme:
    """What a backend accepts: ``name://<target>?<options>``.

    `target` describes the target for humans ("/dev/videoN", "PATH", "HOST:PORT"); empty means the
    scheme takes none. `target_required` says whether it must be given.
    """

    name: str
    target: str = ""
    options: Mapping[str, Opt] = field(default_factory=dict)
    target_required: bool = False
    summary: str = ""

    def form(self) -> str:
        """The expected form, e.g. ``v4l2:///dev/videoN?width=INT&fps=INT``."""
        query = "&".join(f"{k}={o.placeholder()}" for k, o in self.options.items())
        return f"{self.name}://{self.target}" + (f"[?{query}]" if query else "")

    def describe_options(self) -> str:
        if not self.options:
            return "no options"
        parts = []
        for k, o in self.options.items():
            default = "" if o.default is None else f", default {_show(o.default)}"
            parts.append(f"{k} ({o.help}{default})" if o.help else f"{k}{default}")
        return "options: " + "; ".join(parts)

    def defaults(self) -> dict[str, Any]:
        return {k: o.default for k, o in self.options.items()}


@dataclass(frozen=True)
class DeviceURL:
    """A parsed URL. `options` holds every declared option, defaults filled in."""

    text: str
    scheme: str
    target: str
    options: Mapping[str, Any]
    given: frozenset[str] = frozenset()

    def __getitem__(self, name: str) -> Any:
        return self.options[name]

    def __str__(self) -> str:
        return self.text


def split(text: str) -> tuple[str, str, list[tuple[str, str]]]:
    """Split ``scheme://target?query`` into its parts, without validating options.

    Raises BadURL if there is no ``scheme://``.
    """
    if not isinstance(text, str) or "://" not in text:
        raise BadURL(f"bad device URL {text!r}: expected the form scheme://target?option=value")
    scheme, rest = text.split("://", 1)
    if not scheme or not scheme.replace("+", "").replace("-", "").isalnum():
        raise BadURL(f"bad device URL {text!r}: {scheme!r} is not a scheme name")
    target, _, query = rest.partition("?")
    pairs = urllib.parse.parse_qsl(query, keep_blank_values=True) if query else []
    if query and not pairs:
        raise BadURL(f"bad device URL {text!r}: the query {query!r} has no option=value pairs")
    for bit in query.split("&") if query else []:
        if bit and "=" not in bit:
            raise BadURL(f"bad device URL {text!r}: option {bit!r} has no value (write {bit}=VALUE)")
    return scheme.lower(), urllib.parse.unquote(target), pairs


def parse(text: str, schemes: Mapping[str, Scheme], kind: str = "device") -> DeviceURL:
    """Parse and validate `text` against the schemes a device class offers.

    `kind` names the device class in messages ("camera", "link").
    """
    scheme_name, target, pairs = split(text)
    scheme = schemes.get(scheme_name)
    if scheme is None:
        known = ", ".join(f"{s.name}://" for s in schemes.values())
        raise BadURL(f"bad {kind} URL {text!r}: unknown scheme {scheme_name}://; known: {known}")

    def fail(why: str) -> BadURL:
        return BadURL(f"bad {kind} URL {text!r}: {why}; expected {scheme.form()}; {scheme.describe_options()}")

    if scheme.target_required and not target:
        raise fail(f"{scheme.name}:// needs a target ({scheme.target})")
    if not scheme.target and target:
        raise fail(f"{scheme.name}:// takes no target, got {target!r}")
    values = scheme.defaults()
    given: set[str] = set()
    for name, raw in pairs:
        opt = scheme.options.get(name)
        if opt is None:
            # One line naming the URL, the key and the nearest known key: a typo is the usual
            # cause, and the whole form would bury the one word to fix.
            near = difflib.get_close_matches(name, list(scheme.options), n=1)
            hint = f"did you mean {near[0]!r}?" if near else f"known: {', '.join(scheme.options) or 'none'}"
            raise BadURL(f"{kind} {text}: unknown option {name!r} ({hint})")
        if name in given:
            raise fail(f"option {name!r} given twice")
        try:
            values[name] = opt.convert(name, raw)
        except ValueError as exc:
            raise fail(str(exc)) from None
        given.add(name)
    return DeviceURL(text=text, scheme=scheme.name, target=target, options=values, given=frozenset(given))


def build(scheme: str, target: str = "", **options: Any) -> str:
    """The URL text for `scheme`, `target` and options (None values left out)."""
    query = urllib.parse.urlencode({k: _show(v) for k, v in options.items() if v is not None}, safe="/:,")
    return f"{scheme}://{target}" + (f"?{query}" if query else "")
