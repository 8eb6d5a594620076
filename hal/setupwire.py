# SPDX-License-Identifier: MIT
"""Setting an edge up from the console: the host's requests, the edge's replies and its previews.

Three messages on the link the blob packets use, with the common header of `hal.wire`'s small
messages (magic, version, type, flags, camera id; bytes 10 and 11 the auth tag length and key
id; a signed one ends with the tag after its CRC), so the rig key vouches for them as for the
rest. Images stay on the edge: it sends a preview only while the console asks for one, at a
few frames a second, and models are learned where the full-resolution frames are::

    SETUP (type 6, host -> edge), 28 + n bytes
      0  10  magic, version, type, flags (0), camera id
     10   2  auth tag length, key id
     12   4  epoch: the edge process it is for (its sync epoch); another epoch ignores it
     16   4  request id: the edge carries out each request once, and none older than the
             newest it took (a replayed datagram does nothing)
     20   1  op: 1 preview, 2 background, 3 learn a colour class, 4 save the models
     21   1  reserved, 0
     22   2  n: payload length
     24   n  payload: a UTF-8 JSON object, the op's arguments (`SetupRequest`)
   24+n   4  CRC-32 of every byte before it

    SETUP REPLY (type 7, edge -> host), 28 + n bytes
      0..23  as SETUP (the request's id and op echoed), byte 21 the state: 0 working,
             1 done, 2 failed
     24   n  payload: a UTF-8 JSON object {"text": what to show the operator, "status": the
             edge's set-up status (sizes, classes, unsaved changes), optional}
   24+n   4  CRC-32

    PREVIEW (type 8, edge -> host), 48 + n bytes: one slice of one preview JPEG
      0  12  as above
     12   4  epoch
     16   4  preview number, counting from 0 in each epoch
     20   1  mode: 1 the frame, 2 the foreground mask, 3 the colour classes
     21   1  slice index
     22   1  slice count (1..255): the JPEG is the slices joined in order
     23   1  reserved, 0
     24   2  preview width px
     26   2  preview height px
     28   8  t_capture_ns: the frame's capture instant, edge clock
     36   2  n: slice length
     38   2  reserved, 0
     40   4  the frame's seq (the camera's, as in its blob packet)
     44   n  the slice's bytes
   44+n   4  CRC-32

Decoding checks lengths, CRC, op, state, mode and slice numbers, parses the JSON and checks
every argument's type and range (`SetupRequest`), and raises WireError naming what is wrong.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from hal.errors import WireError
from hal.wire import MAGIC, MAX_AUTH_TAG, MAX_DATAGRAM, VERSION

__all__ = ["MSG_SETUP", "MSG_SETUP_REPLY", "MSG_PREVIEW", "OPS", "MODES", "STATES", "SLICE_BYTES", "SetupRequest",
           "SetupReply", "PreviewSlice", "encode", "decode", "slices", "ROLES"]

MSG_SETUP, MSG_SETUP_REPLY, MSG_PREVIEW = 6, 7, 8
OPS = {1: "preview", 2: "background", 3: "learn", 4: "save"}
MODES = {1: "frame", 2: "mask", 3: "classes"}
STATES = {0: "working", 1: "done", 2: "failed"}
ROLES = ("head", "hands", "feet", "torso")      # edge.colour.ROLES, restated: hal does not import edge

_HEAD = struct.Struct("<4sBBHHBBIIBBH")
_PREVIEW = struct.Struct("<4sBBHHBBIIBBBBHHqHHI")
_CRC = struct.Struct("<I")
# The largest slice that, signed, still fits a datagram.
SLICE_BYTES = MAX_DATAGRAM - _PREVIEW.size - _CRC.size - MAX_AUTH_TAG
_MAX_PAYLOAD = MAX_DATAGRAM - _HEAD.size - _CRC.size - MAX_AUTH_TAG
_MAX_NAME = 32


@dataclass(frozen=True)
class SetupRequest:
    """A request from the console to one edge. op and its args (pixel coordinates are the
    calibrated image's, as the blob packets' centroids):

    * preview: mode ("frame", "mask", "classes"), width px (16..1280), fps (0.2..10), hold_s
      (1..30): previews are sent for hold_s after the newest such request, then stop;
    * background: frames (2..300), every (1..100), occupied (bool): capture the background
      from the running camera, with the performer in view when occupied;
    * learn: class (a name, 1..32 characters of letters, digits, _ and -), blobs (of ROLES;
      may be empty: a class the tracker uses by its name), regions ([[x, y, w, h], ...]) and
      points ([[x, y], ...]), at least one of the two, add (bool: add to the class's pixels,
      not replace them), preview (the number of the preview they were drawn on; None: the
      next frame): train that class on that frame, at the camera's full resolution;
    * save: (none) write the models the edge runs with to its model files.
    """

    camera_id: int
    epoch: int
    request_id: int
    op: str
    args: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class SetupReply:
    """The edge's answer to request `request_id`: state ("working", "done", "failed"), text for
    the operator, status: the edge's set-up status (a JSON object) or None."""

    camera_id: int
    epoch: int
    request_id: int
    op: str
    state: str
    text: str = ""
    status: Mapping[str, Any] | None = None


@dataclass(frozen=True)
class PreviewSlice:
    """Slice `index` of `count` of preview `number`'s JPEG (mode, size px, the frame's capture
    instant and seq)."""

    camera_id: int
    epoch: int
    number: int
    mode: str
    index: int
    count: int
    width: int
    height: int
    t_capture_ns: int
    data: bytes
    seq: int = 0


def _code(table: Mapping[int, str], name: str, what: str) -> int:
    for k, v in table.items():
        if v == name:
            return k
    raise WireError(f"{what} {name!r}: not one of {', '.join(table.values())}")


def _seal(body: bytes) -> bytes:
    return body + _CRC.pack(zlib.crc32(body))


def _cut(text: str, excess_bytes: int) -> str:
    """`text` shortened by at least `excess_bytes` UTF-8 bytes (JSON escapes count), ending in "…"."""
    keep = len(text)
    while keep > 0 and len(json.dumps(text[:keep] + "…", ensure_ascii=False)) > len(json.dumps(text, ensure_ascii=False)) - excess_bytes:
        keep -= max(1, (keep // 8))
    return text[:max(0, keep)] + "…"


def _json(obj: Mapping[str, Any], what: str) -> bytes:
    payload = json.dumps(obj, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode()
    if len(payload) > _MAX_PAYLOAD:
        raise WireError(f"{what}: {len(payload)} bytes of arguments, more than the {_MAX_PAYLOAD} that fit a datagram")
    return payload


def encode(message: SetupRequest | SetupReply | PreviewSlice) -> bytes:
    """The datagram of a set-up message (unsigned; `hal.wire.sign` signs it). A request's
    arguments are checked as `decode` checks them, so a bad one fails here, at the sender."""
    try:
        if isinstance(message, SetupRequest):
            args = check_args(message.op, message.args)
            payload = _json(args, f"setup {message.op} for camera {message.camera_id}")
            return _seal(_HEAD.pack(MAGIC, VERSION, MSG_SETUP, 0, message.camera_id, 0, 0, message.epoch,
                                    message.request_id, _code(OPS, message.op, "setup op"), 0, len(payload)) + payload)
        if isinstance(message, SetupReply):
            body: dict[str, Any] = {"text": str(message.text)}
            if message.status is not None:
                body["status"] = dict(message.status)
            payload = json.dumps(body, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode()
            if len(payload) > _MAX_PAYLOAD:
                # The edge's own words: cut to what fits (the status first kept whole) rather than lost.
                body["text"] = _cut(body["text"], len(payload) - _MAX_PAYLOAD)
                payload = _json(body, f"setup reply from camera {message.camera_id}")
            return _seal(_HEAD.pack(MAGIC, VERSION, MSG_SETUP_REPLY, 0, message.camera_id, 0, 0, message.epoch,
                                    message.request_id, _code(OPS, message.op, "setup op"),
                                    _code(STATES, message.state, "setup state"), len(payload)) + payload)
        if isinstance(message, PreviewSlice):
            if not 1 <= message.count <= 255 or not 0 <= message.index < message.count:
                raise WireError(f"preview slice {message.index} of {message.count}: not a slice number")
            if len(message.data) > SLICE_BYTES:
                raise WireError(f"preview slice: {len(message.data)} bytes, more than {SLICE_BYTES}")
            return _seal(_PREVIEW.pack(MAGIC, VERSION, MSG_PREVIEW, 0, message.camera_id, 0, 0, message.epoch,
                                       message.number, _code(MODES, message.mode, "preview mode"), message.index,
                                       message.count, 0, message.width, message.height, message.t_capture_ns,
                                       len(message.data), 0, message.seq & 0xFFFFFFFF) + bytes(message.data))
    except struct.error as exc:
        raise WireError(f"{type(message).__name__} for camera {message.camera_id}: a field is out of range "
                        f"({exc})") from exc
    raise TypeError(f"not a set-up message: {message!r}")


def _body(data: bytes, head: struct.Struct, length_at: int, what: str) -> tuple[tuple, bytes]:
    """(header fields, payload) of a variable-length message, its size and CRC checked."""
    if len(data) < head.size + _CRC.size:
        raise WireError(f"{what}: truncated, {len(data)} bytes")
    fields = head.unpack_from(data, 0)
    tag_len = data[10]
    if tag_len > MAX_AUTH_TAG:
        raise WireError(f"{what}: header claims a {tag_len}-byte tag, more than fit")
    n = struct.unpack_from("<H", data, length_at)[0]
    expected = head.size + n + _CRC.size + tag_len
    if len(data) != expected:
        kind = "truncated" if len(data) < expected else "oversized"
        raise WireError(f"{what} from camera {fields[4]}: {kind}, {len(data)} bytes where it has {expected}")
    end = head.size + n
    if zlib.crc32(memoryview(data)[:end]) != _CRC.unpack_from(data, end)[0]:
        raise WireError(f"{what} from camera {fields[4]}: bad checksum")
    return fields, bytes(data[head.size:end])


def _object(payload: bytes, what: str) -> dict[str, Any]:
    try:
        obj = json.loads(payload.decode("utf-8"), parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    except (UnicodeDecodeError, ValueError) as exc:
        raise WireError(f"{what}: the payload is not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise WireError(f"{what}: the payload is not a JSON object")
    return obj


def decode(data: bytes) -> SetupRequest | SetupReply | PreviewSlice:
    """Parse a set-up message (types 6, 7, 8). Raises WireError naming what is wrong."""
    if len(data) > MAX_DATAGRAM:
        raise WireError(f"setup message: {len(data)} bytes, more than the {MAX_DATAGRAM}-byte maximum")
    if len(data) < 6 or data[:4] != MAGIC or data[4] != VERSION:
        raise WireError("setup message: not a blobcap message of this version")
    kind = data[5]
    if kind in (MSG_SETUP, MSG_SETUP_REPLY):
        what = "setup request" if kind == MSG_SETUP else "setup reply"
        (_m, _v, _t, _f, cam, _tl, _kid, epoch, rid, op, state, _n), payload = _body(data, _HEAD, 22, what)
        if op not in OPS:
            raise WireError(f"{what} for camera {cam}: unknown op {op}")
        obj = _object(payload, f"{what} for camera {cam}")
        if kind == MSG_SETUP:
            if state:
                raise WireError(f"{what} for camera {cam}: reserved byte 21 is {state}, not 0")
            return SetupRequest(cam, epoch, rid, OPS[op], check_args(OPS[op], obj, f"{what} for camera {cam}"))
        if state not in STATES:
            raise WireError(f"{what} from camera {cam}: unknown state {state}")
        text, status = obj.get("text", ""), obj.get("status")
        if not isinstance(text, str) or not (status is None or isinstance(status, dict)):
            raise WireError(f"{what} from camera {cam}: text must be a string and status an object")
        return SetupReply(cam, epoch, rid, OPS[op], STATES[state], text, status)
    if kind == MSG_PREVIEW:
        fields, payload = _body(data, _PREVIEW, 36, "preview slice")
        (_m, _v, _t, _f, cam, _tl, _kid, epoch, number, mode, index, count, _r, w, h, t_cap, _n, _r2, seq) = fields
        if mode not in MODES:
            raise WireError(f"preview slice from camera {cam}: unknown mode {mode}")
        if not (1 <= count and index < count):
            raise WireError(f"preview slice from camera {cam}: slice {index} of {count}")
        if not (w and h):
            raise WireError(f"preview slice from camera {cam}: a {w}×{h} image")
        return PreviewSlice(cam, epoch, number, MODES[mode], index, count, w, h, t_cap, payload, seq)
    raise WireError(f"setup message: unknown message type {kind}")


def slices(jpeg: bytes, camera_id: int, epoch: int, number: int, mode: str, size: tuple[int, int],
           t_capture_ns: int, seq: int = 0) -> list[PreviewSlice]:
    """One preview JPEG as the slices that carry it. Raises WireError when it needs more than
    255 (about 280 kB: a preview that large is a mistake)."""
    count = max(1, math.ceil(len(jpeg) / SLICE_BYTES))
    if count > 255:
        raise WireError(f"preview of {len(jpeg)} bytes: more than 255 slices; make it smaller")
    return [PreviewSlice(camera_id, epoch, number, mode, i, count, size[0], size[1], t_capture_ns,
                         jpeg[i * SLICE_BYTES:(i + 1) * SLICE_BYTES], seq) for i in range(count)]


# -- the arguments ---------------------------------------------------------------------------------

def _number(args: Mapping[str, Any], key: str, lo: float, hi: float, default: float, what: str,
            integer: bool = False) -> float:
    v = args.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not float(v).is_integer()) \
            or not (lo <= v <= hi):
        kind = "an integer" if integer else "a number"
        raise WireError(f"{what}: {key} must be {kind} in [{lo:g}, {hi:g}], not {v!r}")
    return int(v) if integer else float(v)


def _boxes(args: Mapping[str, Any], key: str, n: int, what: str) -> list[list[int]]:
    v = args.get(key, [])
    if not isinstance(v, list) or len(v) > 16:
        raise WireError(f"{what}: {key} must be a list of at most 16")
    out = []
    for item in v:
        if not (isinstance(item, list) and len(item) == n and all(
                isinstance(c, (int, float)) and not isinstance(c, bool) and 0 <= c <= 65535 for c in item)):
            raise WireError(f"{what}: each of {key} must be {n} pixel coordinates in [0, 65535], not {item!r}")
        out.append([int(round(c)) for c in item])
    return out


def check_args(op: str, args: Mapping[str, Any], what: str = "setup request") -> dict[str, Any]:
    """`args` checked for `op` (SetupRequest) and completed with defaults. Raises WireError."""
    what = f"{what} ({op})"
    if not isinstance(args, Mapping):
        raise WireError(f"{what}: arguments must be an object")
    known = {"preview": {"mode", "width", "fps", "hold_s"}, "background": {"frames", "every", "occupied"},
             "learn": {"class", "blobs", "regions", "points", "add", "preview"}, "save": set()}
    if op not in known:
        raise WireError(f"setup op {op!r}: not one of {', '.join(known)}")
    extra = sorted(set(args) - known[op])
    if extra:
        raise WireError(f"{what}: unknown argument {extra[0]!r}")
    if op == "preview":
        mode = args.get("mode", "frame")
        if mode not in MODES.values():
            raise WireError(f"{what}: mode {mode!r} is not one of {', '.join(MODES.values())}")
        return {"mode": mode, "width": _number(args, "width", 16, 1280, 320, what, True),
                "fps": _number(args, "fps", 0.2, 10, 2.0, what), "hold_s": _number(args, "hold_s", 1, 30, 3.0, what)}
    if op == "background":
        occupied = args.get("occupied", False)
        if not isinstance(occupied, bool):
            raise WireError(f"{what}: occupied must be true or false")
        return {"frames": _number(args, "frames", 2, 300, 30, what, True),
                "every": _number(args, "every", 1, 100, 1, what, True), "occupied": occupied}
    if op == "learn":
        name = args.get("class")
        if not (isinstance(name, str) and 1 <= len(name) <= _MAX_NAME
                and all(ch.isascii() and (ch.isalnum() or ch in "_-") for ch in name)):
            raise WireError(f"{what}: class must be a name of 1..{_MAX_NAME} letters, digits, _ or -, not {name!r}")
        blobs = args.get("blobs", [])
        if not (isinstance(blobs, list) and all(b in ROLES for b in blobs) and len(set(blobs)) == len(blobs)):
            raise WireError(f"{what}: blobs must be a list of distinct {', '.join(ROLES)}, not {blobs!r}")
        regions, points = _boxes(args, "regions", 4, what), _boxes(args, "points", 2, what)
        if not regions and not points:
            raise WireError(f"{what}: give the class at least one region or point")
        if any(w < 1 or h < 1 for _x, _y, w, h in regions):
            raise WireError(f"{what}: a region is empty")
        add = args.get("add", False)
        if not isinstance(add, bool):
            raise WireError(f"{what}: add must be true or false")
        preview = args.get("preview")
        if preview is not None:
            preview = _number(args, "preview", 0, 0xFFFFFFFF, 0, what, True)
        return {"class": name, "blobs": list(blobs), "regions": regions, "points": points, "add": add,
                "preview": preview}
    return {}
