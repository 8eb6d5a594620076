# SPDX-License-Identifier: MIT
"""The rig key: who may speak on the rig's UDP links, and the edge-start epoch.

Every datagram between the edges and the host (blob packets, clock sync, end of stream,
corrections) carries, when the rig has a key, a 16-byte tag: keyed BLAKE2s (RFC 7693, the
standard library's `hashlib.blake2s`) over every byte before it, and the key's id in its header
(`hal.wire`, which owns the byte layout, writes and checks both: `wire.sign`, `wire.verify`).
A packet built with our own encoder but without the key is then refused before the host looks
at what it says. Replays of authentic packets are refused by the host's per-camera window over
the packet counter (`host.receiver`), whose high 32 bits are the edge's epoch (`epoch_from_wall`),
so a restarted edge (a newer epoch) is accepted and a recording of an older run is not.

The key file holds 32 random bytes as 64 hex digits and a newline, readable by its owner only
(mode 0600; `load` refuses a file others can read, as ssh does). `make` writes a new one.

    key = auth.make("rig.key")           # once, on the host; copy it to each edge PC
    key = auth.load("rig.key")           # RigKey: .key_id (1..255) names it on the wire
    tag = key.tag(data)                  # 16 bytes
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import threading
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from hal.errors import ConfigError

__all__ = ["TAG_SIZE", "KEY_SIZE", "RigKey", "make", "load", "epoch_from_wall", "epoch_newer", "new_epoch"]

TAG_SIZE = 16
KEY_SIZE = 32
_PERSON_TAG = b"blobcap1"    # domain separation: the same key never tags anything else this way
_PERSON_ID = b"blobcapK"
EPOCH_TICK_NS = 10_000_000   # 10 ms: two starts of one edge are further apart than that


@dataclass(frozen=True)
class RigKey:
    """A rig's shared secret. key_id: 1..255, derived from the secret (not secret itself), so a
    host given another rig's key can say "key id 17, this host has 42" instead of "bad tag"."""

    secret: bytes = field(repr=False)
    source: str = "<key>"

    def __post_init__(self) -> None:
        if not isinstance(self.secret, bytes) or len(self.secret) != KEY_SIZE:
            raise ConfigError(f"rig key {self.source}: must be {KEY_SIZE} bytes; make one with "
                              f"`blobcap-host key new FILE`")

    @cached_property
    def key_id(self) -> int:
        digest = hashlib.blake2s(self.secret, digest_size=1, person=_PERSON_ID).digest()[0]
        return digest or 1   # 0 means "unauthenticated" on the wire

    @cached_property
    def _keyed(self) -> "hashlib._Hash":
        # The keyed state after the key block, copied per message: half the cost of keying anew.
        return hashlib.blake2s(digest_size=TAG_SIZE, key=self.secret, person=_PERSON_TAG)

    def tag(self, data: bytes | memoryview) -> bytes:
        """The TAG_SIZE-byte tag of `data` (a few µs for a blob packet: `blobcap-host bench --auth`)."""
        h = self._keyed.copy()
        h.update(data)
        return h.digest()

    def check(self, data: bytes | memoryview, tag: bytes | memoryview) -> bool:
        """Whether `tag` is this key's tag of `data` (constant time)."""
        return hmac.compare_digest(self.tag(data), bytes(tag))


def make(path: str | os.PathLike, *, overwrite: bool = False) -> RigKey:
    """Write a new random key to `path` (mode 0600, created so; refuses an existing file unless
    `overwrite`) and return it."""
    p = Path(path)
    secret = secrets.token_bytes(KEY_SIZE)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError as exc:
        raise ConfigError(f"rig key {p}: already exists; keep it (every edge has a copy) or remove it "
                          f"first") from exc
    except OSError as exc:
        raise ConfigError(f"rig key {p}: cannot create it ({exc.strerror})") from exc
    with os.fdopen(fd, "w") as f:
        os.fchmod(f.fileno(), 0o600)   # O_CREAT's mode does not apply to an overwritten file
        f.write(secret.hex() + "\n")
    return RigKey(secret, str(p))


def load(path: str | os.PathLike) -> RigKey:
    """Read a key file. ConfigError (one line, naming the file and the fix) if it is missing,
    readable by others, or not 64 hex digits."""
    p = Path(path)
    try:
        st = p.stat()
        text = p.read_text(encoding="ascii")
    except FileNotFoundError as exc:
        raise ConfigError(f"rig key {p}: no such file; make one with `blobcap-host key new {p}` and copy "
                          f"it to every edge") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"rig key {p}: cannot read it ({getattr(exc, 'strerror', None) or exc})") from exc
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"rig key {p}: not a regular file")
    if st.st_mode & 0o077:
        raise ConfigError(f"rig key {p}: readable by others (mode {stat.S_IMODE(st.st_mode):o}); "
                          f"`chmod 600 {p}`")
    word = text.strip()
    try:
        secret = bytes.fromhex(word)
    except ValueError:
        secret = b""
    if len(secret) != KEY_SIZE:
        raise ConfigError(f"rig key {p}: not {2 * KEY_SIZE} hex digits; make a new one with "
                          f"`blobcap-host key new FILE`")
    return RigKey(secret, str(p))


def epoch_from_wall(wall_ns: int) -> int:
    """An edge start's epoch (32 bits) from the wall clock at its start: 10 ms ticks, so a later
    start has a later epoch (compared modulo 2³², `epoch_newer`: good for 248 days between two
    starts one host sees). The wall clock, not the monotonic one: a reboot must not go back."""
    return (int(wall_ns) // EPOCH_TICK_NS) & 0xFFFFFFFF


_last_epoch: int | None = None
_epoch_lock = threading.Lock()


def new_epoch() -> int:
    """This edge start's epoch: `epoch_from_wall` of now, and later than any this process made
    before (two links of one process, or a test's restarted edge, within one 10 ms tick)."""
    global _last_epoch
    with _epoch_lock:
        e = epoch_from_wall(time.time_ns())
        if _last_epoch is not None and not epoch_newer(e, _last_epoch):
            e = (_last_epoch + 1) & 0xFFFFFFFF
        _last_epoch = e
        return e


def epoch_newer(a: int, b: int) -> bool:
    """Whether epoch `a` is later than `b` (serial-number arithmetic, RFC 1982)."""
    d = (int(a) - int(b)) & 0xFFFFFFFF
    return 0 < d < 0x80000000
