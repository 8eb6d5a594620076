# SPDX-License-Identifier: MIT
"""The rig key and signed datagrams: golden bytes, every way a datagram fails, key files."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal import auth, wire
from hal.errors import ConfigError, WireError
from tests.test_wire import golden_messages, golden_packet

FIXTURES = Path(__file__).parent / "fixtures"
# A fixed test key (never a real rig's): the golden bytes must not depend on randomness.
KEY = auth.RigKey(bytes(range(32)), "test key")
OTHER = auth.RigKey(bytes(range(1, 33)), "other key")


def _hex(name: str) -> bytes:
    return bytes.fromhex("".join((FIXTURES / name).read_text().split()))


def all_messages() -> dict[str, bytes]:
    out = {"blob_packet": wire.encode(golden_packet())}
    out.update({k: wire.encode_message(m) for k, m in golden_messages().items()})
    return out


def test_golden_signed_blob_packet():
    signed = wire.sign(wire.encode(golden_packet()), KEY)
    assert signed == _hex("blob_packet_signed_v1.hex")
    assert len(signed) == 252 + auth.TAG_SIZE
    assert signed[52] == auth.TAG_SIZE and signed[53] == KEY.key_id
    wire.verify(signed, KEY)
    packet = wire.decode(signed)
    assert packet.key_id == KEY.key_id and packet.auth_tag == signed[-16:]
    assert packet.blobs == golden_packet().blobs and packet.counter == golden_packet().counter


@pytest.mark.parametrize("name", ["sync_request", "sync_reply", "end_of_stream", "correction"])
def test_every_message_signs_verifies_and_decodes_to_itself(name):
    plain = all_messages()[name]
    signed = wire.sign(plain, KEY)
    assert len(signed) == len(plain) + auth.TAG_SIZE
    assert signed[10] == auth.TAG_SIZE and signed[11] == KEY.key_id
    wire.verify(signed, KEY)
    assert wire.decode_message(signed) == golden_messages()[name]
    # The unsigned golden bytes are unchanged by the header's split field (bytes 10, 11 are 0).
    assert plain == _hex(f"{name}_v1.hex")


@pytest.mark.parametrize("name", ["blob_packet", "sync_request", "sync_reply", "end_of_stream", "correction"])
def test_unsigned_forged_and_other_rigs_messages_are_refused_with_their_cause(name):
    plain = all_messages()[name]
    with pytest.raises(wire.AuthError) as e:
        wire.verify(plain, KEY)
    assert e.value.cause == "unsigned"
    with pytest.raises(wire.AuthError) as e:
        wire.verify(wire.sign(plain, OTHER), KEY)
    assert e.value.cause == "wrong key" and str(KEY.key_id) in str(e.value)
    # Our own encoder's packet, "signed" with a made-up tag under the right key id: bad tag.
    signed = bytearray(wire.sign(plain, KEY))
    signed[-1] ^= 0x01
    with pytest.raises(wire.AuthError) as e:
        wire.verify(bytes(signed), KEY)
    assert e.value.cause == "bad tag"


@settings(max_examples=300, deadline=None, database=None)
@given(st.sampled_from(["blob_packet", "sync_request", "sync_reply", "end_of_stream", "correction"]),
       st.integers(min_value=0), st.integers(min_value=1, max_value=255))
def test_any_changed_byte_is_refused(name, where, xor):
    signed = bytearray(wire.sign(all_messages()[name], KEY))
    k = where % len(signed)
    signed[k] ^= xor
    with pytest.raises(wire.AuthError):
        wire.verify(bytes(signed), KEY)


@settings(max_examples=300, deadline=None, database=None)
@given(st.binary(max_size=1300))
def test_garbage_is_refused_as_an_auth_error_never_anything_else(data):
    with pytest.raises(wire.AuthError):
        wire.verify(data, KEY)


def test_sign_refuses_what_it_cannot_sign():
    with pytest.raises(WireError, match="already signed"):
        wire.sign(wire.sign(all_messages()["correction"], KEY), KEY)
    with pytest.raises(WireError, match="not a blobcap message"):
        wire.sign(b"hello", KEY)


def test_key_file_round_trip_mode_and_errors(tmp_path):
    path = tmp_path / "rig.key"
    made = auth.make(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert len(path.read_text().strip()) == 64
    loaded = auth.load(path)
    assert loaded.secret == made.secret and 1 <= loaded.key_id <= 255
    with pytest.raises(ConfigError, match="already exists"):
        auth.make(path)
    assert auth.make(path, overwrite=True).secret != made.secret
    os.chmod(path, 0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        auth.load(path)
    with pytest.raises(ConfigError, match="no such file.*key new"):
        auth.load(tmp_path / "missing.key")
    bad = tmp_path / "bad.key"
    bad.write_text("not hex\n")
    os.chmod(bad, 0o600)
    with pytest.raises(ConfigError, match="64 hex digits"):
        auth.load(bad)
    for err in (ConfigError,):
        with pytest.raises(err):
            auth.RigKey(b"short")


def test_epochs_order_later_starts_later_even_across_the_wrap():
    t = 1_766_000_000_000_000_000   # a wall-clock instant, ns
    a, b = auth.epoch_from_wall(t), auth.epoch_from_wall(t + 20_000_000)
    assert auth.epoch_newer(b, a) and not auth.epoch_newer(a, b) and not auth.epoch_newer(a, a)
    assert auth.epoch_newer(5, 0xFFFFFFF0)   # past the 2^32 wrap
