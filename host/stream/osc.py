# SPDX-License-Identifier: MIT
"""Open Sound Control 1.0 messages and bundles, both directions: pure functions over bytes.

    data = encode_message("/VMC/Ext/T", [1.5])              # b"/VMC/Ext/T\\0\\0,f\\0\\0?\\xc0\\0\\0"
    decode_message(data)                                    # Message("/VMC/Ext/T", (1.5,))
    packet = encode_bundle([data, ...], timetag=IMMEDIATELY)
    decode(packet)                                          # Bundle(1, (Message(...), ...))

The byte format (OSC 1.0, opensoundcontrol.org spec 1.0):

* every item is a multiple of 4 bytes, big-endian;
* OSC-string: the ASCII bytes, then 1 to 4 NULs so the length is a multiple of 4;
* OSC-blob: an int32 byte count, the bytes, then 0 to 3 NULs to a multiple of 4;
* int32 (tag ``i``) and float32 (tag ``f``): 4 bytes, two's complement / IEEE 754;
* message: the address (an OSC-string starting with ``/``), the type tag string (``,`` then one
  tag per argument: ``i f s b``), then the arguments in order;
* bundle: the OSC-string ``#bundle``, a 64-bit NTP time tag (seconds since 1900-01-01 in the
  high 32 bits, the fraction in the low 32; the value 1 means "immediately"), then elements,
  each an int32 size followed by that many bytes of a message or a nested bundle.

Encoding takes Python values: int → ``i`` (it must fit int32), float (and numpy floats) → ``f``,
str → ``s`` (ASCII), bytes / bytearray / memoryview → ``b``; anything else, and bool, is a
TypeError. Decoding raises `OscError` (a ValueError) for anything malformed: bad padding, a size
beyond the data, an unknown type tag, trailing bytes.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import lru_cache
from typing import Union

import numpy as np

__all__ = ["Message", "Bundle", "OscError", "IMMEDIATELY", "NTP_UNIX_OFFSET_S", "encode_message", "encode_bundle",
           "decode_message", "decode_bundle", "decode", "ntp_timetag", "timetag_unix_s", "osc_string"]

IMMEDIATELY = 1
"""The time tag meaning "now" (63 zero bits, then a 1)."""

NTP_UNIX_OFFSET_S = 2_208_988_800
"""Seconds from the NTP epoch (1900-01-01) to the Unix epoch (1970-01-01)."""

_BUNDLE = b"#bundle\x00"
_INT32 = struct.Struct(">i")
_FLOAT32 = struct.Struct(">f")
_UINT64 = struct.Struct(">Q")


class OscError(ValueError):
    """Bytes that are not a well-formed OSC 1.0 message or bundle."""


Arg = Union[int, float, str, bytes]


@dataclass(frozen=True)
class Message:
    """One OSC message: its address and its arguments (int, float, str, bytes)."""

    address: str
    args: tuple[Arg, ...] = ()


@dataclass(frozen=True)
class Bundle:
    """One OSC bundle: its NTP time tag and its elements (messages or bundles), in order."""

    timetag: int
    elements: tuple[Union[Message, "Bundle"], ...] = ()


# -- encoding ---------------------------------------------------------------------------------


def _pad4(n: int) -> int:
    return (4 - n % 4) % 4


@lru_cache(maxsize=4096)
def osc_string(text: str) -> bytes:
    """The OSC-string of `text`: ASCII, NUL-terminated, padded to a multiple of 4 (cached: the
    addresses and names a stream repeats are encoded once)."""
    raw = text.encode("ascii")
    if b"\x00" in raw:
        raise ValueError(f"an OSC string cannot hold a NUL: {text!r}")
    return raw + b"\x00" * (4 - len(raw) % 4)


def _blob(data: bytes) -> bytes:
    return _INT32.pack(len(data)) + bytes(data) + b"\x00" * _pad4(len(data))


def encode_message(address: str, args=()) -> bytes:
    """The bytes of the message `address` with `args` (module docstring: types)."""
    if not address.startswith("/"):
        raise ValueError(f"an OSC address starts with '/': {address!r}")
    tags = [","]
    parts = []
    for a in args:
        if isinstance(a, bool):
            raise TypeError(f"OSC argument {a!r}: give an int or a float, not a bool")
        if isinstance(a, (float, np.floating)):
            tags.append("f")
            parts.append(_FLOAT32.pack(a))
        elif isinstance(a, (int, np.integer)):
            if not -2**31 <= a < 2**31:
                raise ValueError(f"OSC int32 argument out of range: {a}")
            tags.append("i")
            parts.append(_INT32.pack(a))
        elif isinstance(a, str):
            tags.append("s")
            parts.append(osc_string(a))
        elif isinstance(a, (bytes, bytearray, memoryview)):
            tags.append("b")
            parts.append(_blob(bytes(a)))
        else:
            raise TypeError(f"OSC argument {a!r} ({type(a).__name__}): give an int, float, str or bytes")
    return osc_string(address) + osc_string("".join(tags)) + b"".join(parts)


def encode_bundle(elements, timetag: int = IMMEDIATELY) -> bytes:
    """The bytes of a bundle of `elements` (encoded messages or bundles as bytes, or `Message` /
    `Bundle` values) with the NTP `timetag` (a uint64; `ntp_timetag` makes one)."""
    if not 0 <= timetag < 2**64:
        raise ValueError(f"an OSC time tag is a uint64: {timetag}")
    parts = [_BUNDLE, _UINT64.pack(timetag)]
    for e in elements:
        data = e if isinstance(e, (bytes, bytearray)) else encode(e)
        parts.append(_INT32.pack(len(data)))
        parts.append(bytes(data))
    return b"".join(parts)


def encode(packet: Message | Bundle) -> bytes:
    """The bytes of a `Message` or a `Bundle`."""
    if isinstance(packet, Message):
        return encode_message(packet.address, packet.args)
    if isinstance(packet, Bundle):
        return encode_bundle(packet.elements, packet.timetag)
    raise TypeError(f"not an OSC Message or Bundle: {packet!r}")


def ntp_timetag(unix_s: float) -> int:
    """The NTP time tag of a Unix time in seconds."""
    t = unix_s + NTP_UNIX_OFFSET_S
    if t < 0:
        raise ValueError(f"before the NTP epoch: {unix_s}")
    seconds = int(t)
    fraction = min(round((t - seconds) * 2**32), 2**32 - 1)
    return (seconds << 32) | fraction


def timetag_unix_s(timetag: int) -> float:
    """The Unix time in seconds of an NTP time tag (inverse of `ntp_timetag`, to 2⁻³² s)."""
    return (timetag >> 32) - NTP_UNIX_OFFSET_S + (timetag & 0xFFFFFFFF) / 2**32


# -- decoding ---------------------------------------------------------------------------------


def _read_string(data: bytes, at: int, what: str) -> tuple[str, int]:
    end = data.find(b"\x00", at)
    if end < 0:
        raise OscError(f"{what} at byte {at}: no terminating NUL")
    stop = end + 1 + _pad4(end + 1 - at)
    if stop > len(data):
        raise OscError(f"{what} at byte {at}: its padding runs past the end ({len(data)} bytes)")
    if data[end:stop].strip(b"\x00"):
        raise OscError(f"{what} at byte {at}: padding bytes are not NUL")
    try:
        return data[at:end].decode("ascii"), stop
    except UnicodeDecodeError:
        raise OscError(f"{what} at byte {at}: not ASCII") from None


def decode_message(data: bytes) -> Message:
    """The `Message` in `data` (the whole of it). OscError if malformed."""
    data = bytes(data)
    if len(data) % 4:
        raise OscError(f"an OSC message is a multiple of 4 bytes, not {len(data)}")
    address, at = _read_string(data, 0, "address")
    if not address.startswith("/"):
        raise OscError(f"an OSC address starts with '/': {address!r}")
    if at == len(data):
        raise OscError(f"message {address}: no type tag string")
    tags, at = _read_string(data, at, "type tags")
    if not tags.startswith(","):
        raise OscError(f"message {address}: the type tag string does not start with ',': {tags!r}")
    args: list[Arg] = []
    for tag in tags[1:]:
        if tag in "if":
            if at + 4 > len(data):
                raise OscError(f"message {address}: argument {len(args)} ({tag}) runs past the end")
            args.append((_INT32 if tag == "i" else _FLOAT32).unpack_from(data, at)[0])
            at += 4
        elif tag == "s":
            text, at = _read_string(data, at, f"message {address}: argument {len(args)}")
            args.append(text)
        elif tag == "b":
            if at + 4 > len(data):
                raise OscError(f"message {address}: blob {len(args)} has no size")
            n = _INT32.unpack_from(data, at)[0]
            stop = at + 4 + n + _pad4(n)
            if n < 0 or stop > len(data):
                raise OscError(f"message {address}: blob {len(args)} of {n} bytes runs past the end")
            args.append(data[at + 4:at + 4 + n])
            at = stop
        else:
            raise OscError(f"message {address}: type tag {tag!r} is not one of i f s b")
    if at != len(data):
        raise OscError(f"message {address}: {len(data) - at} bytes after the last argument")
    return Message(address, tuple(args))


def decode_bundle(data: bytes) -> Bundle:
    """The `Bundle` in `data` (the whole of it), nested bundles decoded too. OscError if malformed."""
    data = bytes(data)
    if not data.startswith(_BUNDLE):
        raise OscError("an OSC bundle starts with '#bundle'")
    if len(data) < 16:
        raise OscError(f"an OSC bundle has a time tag: {len(data)} bytes is too short")
    timetag = _UINT64.unpack_from(data, 8)[0]
    at, elements = 16, []
    while at < len(data):
        if at + 4 > len(data):
            raise OscError(f"bundle element at byte {at}: no size")
        n = _INT32.unpack_from(data, at)[0]
        if n <= 0 or n % 4 or at + 4 + n > len(data):
            raise OscError(f"bundle element at byte {at}: size {n} is not a positive multiple of 4 within the data")
        elements.append(decode(data[at + 4:at + 4 + n]))
        at += 4 + n
    return Bundle(timetag, tuple(elements))


def decode(data: bytes) -> Message | Bundle:
    """A message or a bundle, by its first byte."""
    if bytes(data[:1]) == b"#":
        return decode_bundle(data)
    return decode_message(data)
