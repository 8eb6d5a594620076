# SPDX-License-Identifier: MIT
"""A small GenICam (GenApi) XML evaluator: the register nodes a camera driver's features need.

    nodes = NodeMap(xml_bytes, port)       # port: read(address, length) -> bytes, write(address, data)
    nodes.set("Width", 640); nodes.get("PixelFormat") -> "Mono8"; nodes.execute("AcquisitionStart")

Why not the official `genicam` binding (PyPI, EMVA's GenApi reference in C++)? A 3 MB native wheel
per platform for the dozen features a capture needs; and its licence and platform coverage would
become the project's. This module evaluates the node types those features use in the XML files
cameras ship:

* value nodes: ``Integer``, ``Float`` (``Value``/``pValue``, ``Min``/``pMin``, ``Max``/``pMax``, ``Inc``),
  ``Enumeration`` (``EnumEntry``/``Value``), ``Boolean`` (``OnValue``/``OffValue``), ``Command``
  (``CommandValue``/``pCommandValue``), ``StringReg``;
* registers: ``IntReg``, ``MaskedIntReg`` (``Bit`` or ``LSB``/``MSB``), ``FloatReg`` (4 or 8 bytes),
  with ``Address`` plus any ``pAddress``, ``Length``, ``Endianess``, ``Sign``;
* formulas: ``Converter``/``IntConverter`` (``FormulaTo``/``FormulaFrom``, ``pVariable``),
  ``SwissKnife``/``IntSwissKnife`` (``Formula``), in GenICam's C-like formula language.

Not evaluated: selectors' ``pSelected`` (a feature reads whatever the selector currently selects,
which is the device's business), ``pIsAvailable``/``pIsLocked``/``pIsImplemented``, caching (every
read goes to the device), ``ValueIndexed``, ports other than the device's own, ``Struct``. An unknown
node type raises `GenICamError` naming it, so a camera that needs one is found at open, not mid-take.
"""

from __future__ import annotations

import math
import re
import struct
import xml.etree.ElementTree as ET
from collections.abc import Callable
from typing import Any, Protocol

__all__ = ["GenICamError", "NodeMap", "Port", "evaluate"]


class GenICamError(ValueError):
    """An XML this evaluator cannot read, or a feature it does not know."""


class Port(Protocol):
    def read(self, address: int, length: int) -> bytes: ...

    def write(self, address: int, data: bytes) -> None: ...


# -- the formula language ------------------------------------------------------------------------

_TOKEN = re.compile(r"\s*(?:(0[xX][0-9A-Fa-f]+)|(\d+\.\d*(?:[eE][-+]?\d+)?|\.\d+(?:[eE][-+]?\d+)?|\d+[eE][-+]?\d+)"
                    r"|(\d+)|([A-Za-z_][A-Za-z0-9_.]*)|(\*\*|<<|>>|<=|>=|<>|&&|\|\||[-+*/%&|^~!()?:=<>,]))")
# binary operators: precedence (higher binds tighter), right-associative?
_BINARY = {"||": (2, False), "&&": (3, False), "|": (4, False), "^": (5, False), "&": (6, False),
           "=": (7, False), "<>": (7, False), "<": (8, False), ">": (8, False), "<=": (8, False), ">=": (8, False),
           "<<": (9, False), ">>": (9, False), "+": (10, False), "-": (10, False), "*": (11, False),
           "/": (11, False), "%": (11, False), "**": (12, True)}
_FUNCTIONS: dict[str, Callable[..., float]] = {
    "SGN": lambda x: (x > 0) - (x < 0), "NEG": lambda x: -x, "ABS": abs, "SQRT": math.sqrt, "TRUNC": math.trunc,
    "FLOOR": math.floor, "CEIL": math.ceil, "ROUND": lambda x, n=0: round(x, int(n)), "ATAN": math.atan,
    "COS": math.cos, "SIN": math.sin, "TAN": math.tan, "EXP": math.exp, "LN": math.log, "LG": math.log10,
    "ASIN": math.asin, "ACOS": math.acos,
}
_CONSTANTS = {"PI": math.pi, "E": math.e}


def _tokens(text: str) -> list[str]:
    out, pos = [], 0
    text = text.strip()
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if not m or m.end() == pos:
            raise GenICamError(f"formula {text!r}: cannot read it at {text[pos:pos + 10]!r}")
        out.append(m.group(0).strip())
        pos = m.end()
    return out


def evaluate(formula: str, variables: dict[str, float], integer: bool = False) -> float:
    """The value of a GenICam formula (C-like; ``=`` is equality, ``<>`` inequality, ``**`` power).
    `integer`: the Int* node kinds, whose division truncates."""
    toks = _tokens(formula)
    pos = 0

    def peek() -> str | None:
        return toks[pos] if pos < len(toks) else None

    def take() -> str:
        nonlocal pos
        if pos >= len(toks):
            raise GenICamError(f"formula {formula!r} ends early")
        pos += 1
        return toks[pos - 1]

    def atom() -> float:
        t = take()
        if t == "(":
            v = expr(0)
            if take() != ")":
                raise GenICamError(f"formula {formula!r}: missing )")
            return v
        if t in ("-", "+", "~", "!"):
            v = expr(13)
            return {"-": lambda: -v, "+": lambda: v, "~": lambda: ~int(v), "!": lambda: int(not v)}[t]()
        if t[0].isdigit() or t[0] == ".":
            return int(t, 0) if re.fullmatch(r"0[xX][0-9A-Fa-f]+|\d+", t) else float(t)
        if t.upper() in _FUNCTIONS and peek() == "(":
            take()
            args = [expr(0)]
            while peek() == ",":
                take()
                args.append(expr(0))
            if take() != ")":
                raise GenICamError(f"formula {formula!r}: missing ) after {t}(")
            return _FUNCTIONS[t.upper()](*args)
        if t in variables:
            return variables[t]
        if t.upper() in _CONSTANTS:
            return _CONSTANTS[t.upper()]
        raise GenICamError(f"formula {formula!r}: unknown name {t!r}")

    def binary(op: str, a: float, b: float) -> float:
        if op == "/":
            if integer and isinstance(a, int) and isinstance(b, int):
                return int(a / b)
            return a / b
        if op == "%":
            return math.fmod(a, b) if not (isinstance(a, int) and isinstance(b, int)) else int(math.fmod(a, b))
        table: dict[str, Callable[[], float]] = {
            "+": lambda: a + b, "-": lambda: a - b, "*": lambda: a * b, "**": lambda: a ** b,
            "&": lambda: int(a) & int(b), "|": lambda: int(a) | int(b), "^": lambda: int(a) ^ int(b),
            "<<": lambda: int(a) << int(b), ">>": lambda: int(a) >> int(b), "=": lambda: int(a == b),
            "<>": lambda: int(a != b), "<": lambda: int(a < b), ">": lambda: int(a > b), "<=": lambda: int(a <= b),
            ">=": lambda: int(a >= b), "&&": lambda: int(bool(a) and bool(b)), "||": lambda: int(bool(a) or bool(b)),
        }
        return table[op]()

    def expr(min_prec: int) -> float:
        left = atom()
        while True:
            op = peek()
            if op == "?" and min_prec <= 1:
                take()
                yes = expr(0)
                if take() != ":":
                    raise GenICamError(f"formula {formula!r}: ? without :")
                no = expr(1)
                left = yes if left else no
                continue
            if op not in _BINARY:
                return left
            prec, right_assoc = _BINARY[op]
            if prec < min_prec:
                return left
            take()
            right = expr(prec if right_assoc else prec + 1)
            left = binary(op, left, right)

    value = expr(0)
    if pos != len(toks):
        raise GenICamError(f"formula {formula!r}: unexpected {toks[pos]!r}")
    return value


# -- the node map ---------------------------------------------------------------------------------

def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _number(text: str) -> int | float:
    text = text.strip()
    try:
        return int(text, 0)
    except ValueError:
        return float(text)


class NodeMap:
    """The features of one device's GenICam XML, read and written through `port` (module docstring)."""

    def __init__(self, xml: bytes | str, port: Port) -> None:
        try:
            root = ET.fromstring(xml)
        except ET.ParseError as exc:
            raise GenICamError(f"the camera's GenICam XML does not parse: {exc}") from None
        if _local(root.tag) != "RegisterDescription":
            raise GenICamError(f"the camera's GenICam XML has root <{_local(root.tag)}>, not <RegisterDescription>")
        self.port = port
        self.attributes = dict(root.attrib)
        self.nodes: dict[str, ET.Element] = {}
        for el in root.iter():
            name = el.get("Name")
            if name is not None and _local(el.tag) != "EnumEntry" and name not in self.nodes:
                self.nodes[name] = el

    # -- XML helpers --

    def _child(self, el: ET.Element, tag: str) -> ET.Element | None:
        for c in el:
            if _local(c.tag) == tag:
                return c
        return None

    def _text(self, el: ET.Element, tag: str, default: str | None = None) -> str | None:
        c = self._child(el, tag)
        return c.text.strip() if c is not None and c.text is not None else default

    def node(self, name: str) -> ET.Element:
        if name not in self.nodes:
            raise GenICamError(f"the camera has no feature {name!r}")
        return self.nodes[name]

    def has(self, name: str) -> bool:
        return name in self.nodes

    def kind(self, name: str) -> str:
        return _local(self.node(name).tag)

    def _value_of(self, el: ET.Element, tag: str, default: Any = None) -> Any:
        """The literal <Tag> or the value of the node <pTag> names."""
        text = self._text(el, tag)
        if text is not None:
            return _number(text)
        ref = self._text(el, "p" + tag)
        if ref is not None:
            return self.get(ref)
        return default

    # -- registers --

    def _address(self, el: ET.Element) -> int:
        address = 0
        for c in el:
            tag = _local(c.tag)
            if tag == "Address":
                address += int(c.text.strip(), 0)
            elif tag == "pAddress":
                address += int(self.get(c.text.strip()))
            elif tag in ("IntSwissKnife", "pIndex"):
                raise GenICamError(f"register {el.get('Name')!r}: {tag} addressing is not supported")
        return address

    def _register(self, el: ET.Element) -> tuple[int, int, bool]:
        length = int(self._value_of(el, "Length", 4))
        little = (self._text(el, "Endianess", "LittleEndian") or "LittleEndian") == "LittleEndian"
        return self._address(el), length, little

    def _read_int_reg(self, el: ET.Element) -> int:
        address, length, little = self._register(el)
        raw = int.from_bytes(self.port.read(address, length), "little" if little else "big")
        kind = _local(el.tag)
        signed = self._text(el, "Sign", "Unsigned") == "Signed"
        width = length * 8
        if kind == "MaskedIntReg":
            lsb, msb = self._bits(el, width, little)
            raw = (raw >> lsb) & ((1 << (msb - lsb + 1)) - 1)
            width = msb - lsb + 1
        if signed and raw >> (width - 1):
            raw -= 1 << width
        return raw

    def _bits(self, el: ET.Element, width: int, little: bool) -> tuple[int, int]:
        # GenICam numbers bits of big-endian registers from the most significant end (bit 0 = MSB)
        bit = self._text(el, "Bit")
        lsb, msb = (int(bit), int(bit)) if bit is not None else (int(self._text(el, "LSB", "0")),
                                                                  int(self._text(el, "MSB", str(width - 1))))
        if not little:
            lsb, msb = width - 1 - lsb, width - 1 - msb
        return min(lsb, msb), max(lsb, msb)

    def _write_int_reg(self, el: ET.Element, value: int) -> None:
        address, length, little = self._register(el)
        order = "little" if little else "big"
        if _local(el.tag) == "MaskedIntReg":
            lsb, msb = self._bits(el, length * 8, little)
            mask = ((1 << (msb - lsb + 1)) - 1) << lsb
            old = int.from_bytes(self.port.read(address, length), order)
            value = (old & ~mask) | ((int(value) << lsb) & mask)
        value = int(value) & ((1 << (length * 8)) - 1)      # two's complement for signed registers
        self.port.write(address, value.to_bytes(length, order))

    # -- the public verbs --

    def get(self, name: str) -> Any:
        """A feature's value: int, float, str (an enumeration's entry name, a string), bool."""
        el = self.node(name)
        kind = _local(el.tag)
        if kind in ("IntReg", "MaskedIntReg"):
            return self._read_int_reg(el)
        if kind == "FloatReg":
            address, length, little = self._register(el)
            fmt = ("<" if little else ">") + {4: "f", 8: "d"}[length]
            return struct.unpack(fmt, self.port.read(address, length))[0]
        if kind == "StringReg":
            address, length, _ = self._register(el)
            return self.port.read(address, length).split(b"\0", 1)[0].decode("utf-8", "replace")
        if kind in ("Integer", "Float"):
            v = self._value_of(el, "Value")
            if v is None:
                raise GenICamError(f"feature {name!r} has neither Value nor pValue")
            return int(v) if kind == "Integer" else float(v)
        if kind == "Boolean":
            return self._value_of(el, "Value") == self._value_of(el, "OnValue", 1)
        if kind == "Enumeration":
            raw = self._value_of(el, "Value")
            for entry_name, value in self._entries(el):
                if value == raw:
                    return entry_name
            raise GenICamError(f"feature {name!r} reads {raw}, which is none of its entries")
        if kind in ("SwissKnife", "IntSwissKnife"):
            integer = kind == "IntSwissKnife"
            v = evaluate(self._text(el, "Formula") or "", self._variables(el), integer)
            return int(v) if integer else float(v)
        if kind in ("Converter", "IntConverter"):
            integer = kind == "IntConverter"
            variables = self._variables(el)
            variables["TO"] = self.get(self._text(el, "pValue"))
            v = evaluate(self._text(el, "FormulaFrom") or "", variables, integer)
            return int(v) if integer else float(v)
        if kind == "Command":
            return 0
        raise GenICamError(f"feature {name!r} is a <{kind}>, which this GenICam evaluator does not read")

    def _variables(self, el: ET.Element) -> dict[str, Any]:
        return {c.get("Name"): self.get(c.text.strip()) for c in el if _local(c.tag) == "pVariable"}

    def _entries(self, el: ET.Element) -> list[tuple[str, int]]:
        return [(c.get("Name"), int(self._value_of(c, "Value"))) for c in el if _local(c.tag) == "EnumEntry"]

    def entries(self, name: str) -> list[str]:
        """An enumeration's entry names."""
        return [n for n, _ in self._entries(self.node(name))]

    def limits(self, name: str) -> tuple[Any, Any, Any]:
        """(min, max, inc) of an Integer or Float feature; None where the XML gives none."""
        el = self.node(name)
        return self._value_of(el, "Min"), self._value_of(el, "Max"), self._value_of(el, "Inc")

    def set(self, name: str, value: Any) -> None:
        el = self.node(name)
        kind = _local(el.tag)
        if kind in ("IntReg", "MaskedIntReg"):
            self._write_int_reg(el, int(value))
        elif kind == "FloatReg":
            address, length, little = self._register(el)
            self.port.write(address, struct.pack(("<" if little else ">") + {4: "f", 8: "d"}[length], float(value)))
        elif kind in ("Integer", "Float", "Boolean", "Enumeration"):
            if kind == "Boolean":
                value = self._value_of(el, "OnValue", 1) if value else self._value_of(el, "OffValue", 0)
            elif kind == "Enumeration":
                table = dict(self._entries(el))
                if value not in table:
                    raise GenICamError(f"feature {name!r} has no entry {value!r} (it offers {', '.join(table)})")
                value = table[value]
            target = self._text(el, "pValue")
            if target is None:
                raise GenICamError(f"feature {name!r} is read-only (a constant)")
            self.set(target, int(value) if kind != "Float" else float(value))
        elif kind in ("Converter", "IntConverter"):
            variables = self._variables(el)
            variables["FROM"] = value
            raw = evaluate(self._text(el, "FormulaTo") or "", variables, kind == "IntConverter")
            target = self._text(el, "pValue")
            self.set(target, round(raw) if self.kind(target) in ("IntReg", "MaskedIntReg", "Integer") else raw)
        else:
            raise GenICamError(f"feature {name!r} is a <{kind}>, which cannot be set")

    def execute(self, name: str) -> None:
        """Run a Command feature (writes its command value to its register)."""
        el = self.node(name)
        if _local(el.tag) != "Command":
            raise GenICamError(f"feature {name!r} is not a command")
        self.set(self._text(el, "pValue"), int(self._value_of(el, "CommandValue", 1)))
