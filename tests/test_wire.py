# SPDX-License-Identifier: MIT
"""The blob packet: golden bytes, round trips, and every way a datagram can be wrong."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal.errors import WireError
from hal.wire import (BLOB_NAMES, BLOB_SIZE, HEADER_SIZE, MAX_BLOBS, MAX_DATAGRAM, Blob, BlobPacket, Status,
                      decode, encode)

GOLDEN = Path(__file__).parent / "fixtures" / "blob_packet_v1.hex"


def golden_packet() -> BlobPacket:
    blobs = (
        Blob(0, Status.TRACKED, 321.5, 118.25, 850, 850, 40.0, -2.5, 55.0),
        Blob(1, Status.TRACKED, 402.0, 230.75, 310, 310, 12.0, 1.0, 14.0),
        Blob(2, Status.LOST, 250.0, 231.0, 20, 0, 0.0, 0.0, 0.0),
        Blob(3, Status.REINITIALISED, 340.5, 420.0, 560, 560, 30.0, 0.5, 9.0),
        Blob(4, Status.TRACKED, 300.0, 418.5, 575, 575, 28.0, -0.5, 9.5),
        Blob(5, Status.TRACKED, 318.0, 200.0, 2900, 2900, 210.0, 3.0, 560.0),
    )
    return BlobPacket(camera_id=3, seq=1234, counter=1230, t_capture_ns=1_000_000_000_123,
                      t_processed_ns=1_000_001_500_000, t_sent_ns=1_000_001_520_000, width=640, height=480,
                      blobs=blobs, flags=0x2)


def test_golden_bytes():
    expected = bytes.fromhex("".join(GOLDEN.read_text().split()))
    data = encode(golden_packet())
    assert data == expected
    assert len(data) == HEADER_SIZE + 6 * BLOB_SIZE + 4 == 252
    assert decode(expected) == golden_packet()


def test_layout_matches_the_documented_offsets():
    data = encode(golden_packet())
    assert data[:4] == b"BLBC" and data[4] == 1 and data[5] == 1
    assert struct.unpack_from("<H", data, 8)[0] == 3                 # camera id
    assert struct.unpack_from("<H", data, 10)[0] == 6                # blob count
    assert struct.unpack_from("<I", data, 12)[0] == 1234             # frame seq
    assert struct.unpack_from("<q", data, 24)[0] == 1_000_000_000_123  # t_capture_ns
    assert struct.unpack_from("<HH", data, 48) == (640, 480)
    assert struct.unpack_from("<ff", data, 56 + 4) == (321.5, 118.25)  # head x, y
    assert struct.unpack_from("<I", data, 248)[0] == zlib.crc32(data[:248])


def test_six_blobs_fit_far_below_the_datagram_cap():
    assert MAX_BLOBS * BLOB_SIZE + HEADER_SIZE + 4 + 32 <= MAX_DATAGRAM
    assert MAX_BLOBS >= 30


finite32 = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, width=32)
u32 = st.integers(0, 2**32 - 1)
i64 = st.integers(-2**63, 2**63 - 1)


@st.composite
def packets(draw):
    ids = draw(st.lists(st.integers(0, 5), unique=True, max_size=6))
    blobs = tuple(Blob(i, draw(st.sampled_from(list(Status))), draw(finite32), draw(finite32), draw(u32), draw(u32),
                       draw(finite32), draw(finite32), draw(finite32)) for i in ids)
    return BlobPacket(camera_id=draw(st.integers(0, 65535)), seq=draw(u32), counter=draw(st.integers(0, 2**64 - 1)),
                      t_capture_ns=draw(i64), t_processed_ns=draw(i64), t_sent_ns=draw(i64),
                      width=draw(st.integers(0, 65535)), height=draw(st.integers(0, 65535)), blobs=blobs,
                      flags=draw(st.integers(0, 65535)), auth_tag=draw(st.binary(max_size=32)),
                      key_id=draw(st.integers(0, 255)))


@settings(max_examples=300, deadline=None)
@given(packets())
def test_round_trip(packet):
    assert decode(encode(packet)) == packet


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400))
def test_garbage_never_half_parses(data):
    try:
        decode(data)
    except WireError:
        return
    pytest.fail("random bytes decoded as a packet")


def _corrupt(data: bytes, offset: int, value: bytes, fix_crc: bool = True) -> bytes:
    out = bytearray(data)
    out[offset:offset + len(value)] = value
    if fix_crc:
        crc_at = len(out) - 4
        out[crc_at:] = struct.pack("<I", zlib.crc32(bytes(out[:crc_at])))
    return bytes(out)


@pytest.mark.parametrize("make, why", [
    (lambda d: d[:40], "truncated, 40 bytes is shorter than a header"),
    (lambda d: d[:-1], "truncated, 251 bytes where the header implies 252"),
    (lambda d: d + b"\0", "oversized, 253 bytes"),
    (lambda d: d + bytes(MAX_DATAGRAM), "more than the 1200-byte maximum"),
    (lambda d: _corrupt(d, 0, b"XXXX"), "bad magic"),
    (lambda d: _corrupt(d, 4, b"\x02"), "version 2, this host reads version 1"),
    (lambda d: _corrupt(d, 5, b"\x09"), "unknown message type 9"),
    (lambda d: _corrupt(d, 100, b"\xff", fix_crc=False), "bad checksum"),
    (lambda d: _corrupt(d, 56 + 32, b"\x00"), "bad or repeated blob id 0"),
    (lambda d: _corrupt(d, 56, b"\x09"), "bad or repeated blob id 9"),
    (lambda d: _corrupt(d, 57, b"\x05"), "bad status 5 for head"),
    (lambda d: _corrupt(d, 60, struct.pack("<f", float("nan"))), "non-finite value in head"),
    (lambda d: _corrupt(d, 64 + 32, struct.pack("<f", float("inf"))), "non-finite value in left_hand"),
    (lambda d: _corrupt(d, 10, struct.pack("<H", 500)), "more than fit"),
])
def test_bad_datagrams_raise_wire_error_saying_why(make, why):
    with pytest.raises(WireError, match=why):
        decode(make(encode(golden_packet())))


def test_encode_refuses_values_that_do_not_fit():
    p = golden_packet()
    with pytest.raises(WireError, match="out of range"):
        encode(BlobPacket(**{**p.__dict__, "camera_id": 70000}))
    with pytest.raises(WireError, match="at most"):
        encode(BlobPacket(**{**p.__dict__, "blobs": p.blobs * 10}))


def test_positions_travel_as_float32():
    p = golden_packet()
    x = 123.456789
    blob = Blob(0, Status.TRACKED, x, 1.0, 1, 1)
    got = decode(encode(BlobPacket(**{**p.__dict__, "blobs": (blob,)}))).blobs[0]
    assert got.x_px == float(np.float32(x)) and abs(got.x_px - x) < 1e-4
    assert got.name == BLOB_NAMES[0]


# -- clock sync and end of stream ---------------------------------------------------------------------

from hal.clock import ClockModel  # noqa: E402
from hal.wire import (CORRECTION_SIZE, END_OF_STREAM_SIZE, SYNC_REPLY_SIZE, SYNC_REQUEST_SIZE,  # noqa: E402
                      Correction, EndOfStream, EndReason, SyncReply, SyncRequest, TimelineState, decode_message,
                      encode_message, peek_type)

FIXTURES = Path(__file__).parent / "fixtures"


def golden_messages():
    request = SyncRequest(camera_id=2, epoch=0xA1B2C3D4, exchange=17, t0_ns=1_000_000_123_456,
                          model=ClockModel(offset_ns=-3_600_000_250_000, t_ref_ns=999_900_000_000, drift=25e-6,
                                           uncertainty_ns=41_500, rtt_ns=83_000, samples=12, state=2),
                          timeline_domain=0x0123456789ABCDEF, timeline_first_ns=5_000_000_000)
    reply = SyncReply(camera_id=2, epoch=0xA1B2C3D4, exchange=17, host_clock_id=0xFEDCBA9876543210,
                      t0_ns=1_000_000_123_456, t1_ns=4_600_000_400_000, t2_ns=4_600_000_420_000,
                      timeline_domain=0x0123456789ABCDEF, anchor_rec_ns=5_000_000_000,
                      anchor_host_ns=4_601_500_000_000, timeline=TimelineState.SET)
    end = EndOfStream(camera_id=2, epoch=0xA1B2C3D4, counter=900, last_seq=905, frames=900,
                      t_last_capture_ns=1_030_000_000_000, reason=EndReason.SOURCE_ENDED)
    correction = Correction(camera_id=2, epoch=0xA1B2C3D4, sequence=7, swap_hands=True, swap_feet=False,
                            t_capture_ns=1_030_000_000_000, view_deg=-72.5)
    return {"sync_request": request, "sync_reply": reply, "end_of_stream": end, "correction": correction}


@pytest.mark.parametrize("name", ["sync_request", "sync_reply", "end_of_stream", "correction"])
def test_golden_bytes_of_the_other_messages(name):
    message = golden_messages()[name]
    expected = bytes.fromhex("".join((FIXTURES / f"{name}_v1.hex").read_text().split()))
    assert encode_message(message) == expected
    assert decode_message(expected) == message
    assert peek_type(expected) == expected[5]
    assert expected[:4] == b"BLBC" and struct.unpack_from("<H", expected, 8)[0] == 2   # camera id, shared offset


def test_message_sizes_and_documented_offsets():
    m = golden_messages()
    req, rep, end = (encode_message(m[k]) for k in ("sync_request", "sync_reply", "end_of_stream"))
    assert (len(req), len(rep), len(end)) == (SYNC_REQUEST_SIZE, SYNC_REPLY_SIZE, END_OF_STREAM_SIZE) == (88, 84, 48)
    assert struct.unpack_from("<IIIq", req, 12)[::3] == (0xA1B2C3D4, 1_000_000_123_456) and req[5] == 2
    assert struct.unpack_from("<qqd", req, 32) == (-3_600_000_250_000, 999_900_000_000, 25e-6)
    assert struct.unpack_from("<IIHB", req, 56) == (41_500, 83_000, 12, 2)
    assert struct.unpack_from("<Qq", req, 68) == (0x0123456789ABCDEF, 5_000_000_000)
    assert struct.unpack_from("<Q", rep, 20)[0] == 0xFEDCBA9876543210
    assert struct.unpack_from("<qqq", rep, 28) == (1_000_000_123_456, 4_600_000_400_000, 4_600_000_420_000)
    assert struct.unpack_from("<qqB", rep, 60) == (5_000_000_000, 4_601_500_000_000, 2)
    assert struct.unpack_from("<QIIqB", end, 16) == (900, 905, 900, 1_030_000_000_000, 1)
    corr = encode_message(m["correction"])
    assert len(corr) == CORRECTION_SIZE == 44
    assert struct.unpack_from("<IIBxxxqf", corr, 12) == (0xA1B2C3D4, 7, 0b101, 1_030_000_000_000, -72.5)
    for data in (req, rep, end, corr):
        assert struct.unpack_from("<I", data, len(data) - 4)[0] == zlib.crc32(data[:-4])


models = st.builds(ClockModel, offset_ns=i64, t_ref_ns=i64, drift=st.floats(-1e-3, 1e-3),
                   uncertainty_ns=st.integers(-1, 2**32 - 2), rtt_ns=st.integers(-1, 2**32 - 2),
                   samples=st.integers(0, 65535), state=st.integers(0, 2))
u64 = st.integers(0, 2**64 - 1)
messages = st.one_of(
    st.builds(SyncRequest, camera_id=st.integers(0, 65535), epoch=u32, exchange=u32, t0_ns=i64, model=models,
              timeline_domain=u64, timeline_first_ns=i64),
    st.builds(SyncReply, camera_id=st.integers(0, 65535), epoch=u32, exchange=u32, host_clock_id=u64, t0_ns=i64,
              t1_ns=i64, t2_ns=i64, timeline_domain=u64, anchor_rec_ns=i64, anchor_host_ns=i64,
              timeline=st.sampled_from(list(TimelineState))),
    st.builds(EndOfStream, camera_id=st.integers(0, 65535), epoch=u32, counter=st.integers(0, 2**64 - 1),
              last_seq=u32, frames=u32, t_last_capture_ns=i64, reason=st.sampled_from(list(EndReason))),
    st.builds(Correction, camera_id=st.integers(0, 65535), epoch=u32, sequence=u32, swap_hands=st.booleans(),
              swap_feet=st.booleans(), t_capture_ns=i64,
              view_deg=st.one_of(st.none(), st.floats(-180, 180, width=32))),
    packets())


@settings(max_examples=300, deadline=None)
@given(messages)
def test_every_message_round_trips(message):
    assert decode_message(encode_message(message)) == message


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=120), st.sampled_from([1, 2, 3, 4, 5, 9]))
def test_garbage_with_a_valid_prefix_never_half_parses(tail, kind):
    data = b"BLBC\x01" + bytes([kind]) + tail
    try:
        decode_message(data)
    except WireError:
        return
    pytest.fail(f"random bytes decoded as a message of type {kind}")


@pytest.mark.parametrize("name, make, why", [
    ("sync_request", lambda d: d[:-1], "truncated, 87 bytes where it has 88"),
    ("sync_reply", lambda d: d + b"\0", "oversized, 85 bytes"),
    ("end_of_stream", lambda d: _corrupt(d, 20, b"\x01", fix_crc=False), "bad checksum"),
    ("sync_request", lambda d: _corrupt(d, 66, b"\x07"), "bad clock model"),
    ("sync_request", lambda d: _corrupt(d, 48, struct.pack("<d", float("nan"))), "bad clock model"),
    ("sync_reply", lambda d: _corrupt(d, 76, b"\x09"), "bad timeline state 9"),
    ("end_of_stream", lambda d: _corrupt(d, 40, b"\x00"), "bad reason 0"),
    ("end_of_stream", lambda d: _corrupt(d, 4, b"\x02"), "version 2"),
    ("correction", lambda d: _corrupt(d, 20, b"\x09"), "unknown bits"),
    ("correction", lambda d: _corrupt(d, 32, struct.pack("<f", 400.0)), "is not an angle"),
])
def test_bad_messages_raise_wire_error_saying_why(name, make, why):
    with pytest.raises(WireError, match=why):
        decode_message(make(encode_message(golden_messages()[name])))


def test_the_blob_decoder_names_a_message_of_another_type():
    with pytest.raises(WireError, match="is not a blob packet"):
        decode(encode_message(golden_messages()["sync_request"]))
    assert peek_type(b"nope") is None and peek_type(encode(golden_packet())) == 1
