"""The shared Zenoh wire: every record round-trips, and every damaged, foreign or untagged record
is refused and counted."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import wire
from drivers.auth import AuthKey
from drivers.wire import (
    SCHEMAS,
    ApprovedCommand,
    Decoder,
    Encoder,
    Event,
    FalconForce,
    FalconState,
    GateVerdict,
    JointRequest,
    Keys,
    OperatorCommand,
    RobotState,
    WireError,
    decode,
    encode,
)

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
u8 = st.integers(0, 255)
u32 = st.integers(0, 2**32 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)
u64 = st.integers(0, 2**64 - 1)
KEY = AuthKey.generate()


def vec(n):
    return st.tuples(*([finite] * n))


def text(max_bytes):
    return st.text(max_size=max_bytes // 4).filter(lambda s: "\0" not in s and len(s.encode()) <= max_bytes)


messages = st.one_of(
    st.builds(RobotState, finite, vec(6), vec(6), u32, i32, u64),
    st.builds(JointRequest, vec(6), u8, vec(3)),
    st.builds(ApprovedCommand, vec(6), u64, finite, u8),
    st.builds(OperatorCommand, st.integers(0, 65535), text(32), finite),
    st.builds(Event, u8, i32, text(32), text(wire.TEXT_BYTES)),
    st.builds(GateVerdict, u64, u8, finite, finite, finite, text(wire.TEXT_BYTES)),
    st.builds(
        wire.TwinStatus, text(16), text(32), text(wire.TEXT_BYTES), text(16), u64, u64, u64, u64, text(16), finite
    ),
    st.builds(FalconState, vec(3), vec(3), vec(3), u8, u8, u8, u8, u32),
    st.builds(FalconForce, vec(3)),
)


@settings(max_examples=300, deadline=None)
@given(msg=messages, sender=u32, session=u64, seq=u64, t=st.integers(0, 2**63 - 1))
def test_every_message_round_trips_with_its_header(msg, sender, session, seq, t):
    rec = decode(encode(msg, KEY, sender, session, seq, t), KEY)
    assert rec.message == msg
    assert (rec.schema_id, rec.sender_id, rec.session_id, rec.seq, rec.t_mono_ns) == (
        msg.SCHEMA_ID,
        sender,
        session,
        seq,
        t,
    )


@settings(max_examples=100, deadline=None)
@given(msg=messages)
def test_a_record_tagged_with_another_deployments_key_is_refused(msg):
    raw = encode(msg, AuthKey.generate(), 1, 1, 1, 5)
    with pytest.raises(WireError) as e:
        decode(raw, KEY)
    assert e.value.reason == "bad_tag"


def test_a_record_of_the_old_unauthenticated_wire_format_is_refused_with_a_clear_error():
    body = struct.pack("<HHBBHIIQ", wire.MAGIC_V1, ApprovedCommand.SCHEMA_ID, 1, 0, 0, 1, 1, 5) + b"\0" * 60
    old = body + struct.pack("<I", __import__("zlib").crc32(body))
    dec = Decoder(ApprovedCommand, KEY)
    assert dec.decode(old) is None
    assert dec.rejected == {"old_wire_version": 1}
    assert "wire format 1" in dec.last_error and "upgrade" in dec.last_error


def test_nodes_need_a_key_to_encode_or_decode():
    with pytest.raises(WireError, match="key"):
        Encoder("a", None)
    with pytest.raises(WireError, match="key"):
        Decoder(FalconForce, None)
    with pytest.raises(WireError, match="key"):
        encode(FalconForce((0.0,) * 3), b"0" * 32, 1, 1, 1)


def test_each_encoder_is_a_new_random_session_numbered_from_one():
    a, b = Encoder("a", KEY), Encoder("a", KEY)
    ra, rb = decode(a.encode(FalconForce((0.0,) * 3)), KEY), decode(b.encode(FalconForce((0.0,) * 3)), KEY)
    assert ra.sender_id == rb.sender_id and ra.session_id != rb.session_id
    assert ra.seq == rb.seq == 1 and ra.session_id and rb.session_id


def test_the_key_is_never_shown_by_its_repr():
    secret = b"\x01" * 32
    k = AuthKey(secret)
    assert secret.hex() not in repr(k) and secret.hex()[:8] not in str(k) and k.key_id in repr(k)


@settings(max_examples=300, deadline=None)
@given(msg=messages, data=st.data())
def test_any_single_corrupted_byte_is_refused_and_counted(msg, data):
    raw = bytearray(encode(msg, KEY, 7, 9, 1, 123))
    i = data.draw(st.integers(0, len(raw) - 1))
    raw[i] ^= data.draw(st.integers(1, 255))
    dec = Decoder(None, KEY)
    assert dec.decode(bytes(raw)) is None
    assert dec.rejected_total == 1 and dec.accepted == 0 and dec.last_error


@settings(max_examples=200, deadline=None)
@given(blob=st.binary(max_size=400))
def test_random_bytes_never_decode_and_never_raise_anything_but_wire_error(blob):
    try:
        decode(blob, KEY)
    except WireError:
        return
    pytest.fail("random bytes decoded")  # pragma: no cover - a forged tag would be news


def test_truncated_and_foreign_records_are_refused_by_reason():
    good = encode(ApprovedCommand((0.1,) * 6, 3), KEY, 1, 1, 1)
    dec = Decoder(ApprovedCommand, KEY)
    assert dec.decode(good[:10]) is None
    assert dec.decode(encode(JointRequest((0.0,) * 6), KEY, 1, 1, 2)) is None  # right wire, wrong schema for this key
    assert dec.rejected == {"short": 1, "wrong_schema": 1}
    assert dec.decode(good) is not None and dec.accepted == 1


def _retag(body: bytes) -> bytes:
    return body + KEY.tag(body)


def test_an_unknown_schema_or_version_is_refused_even_with_a_valid_tag():
    raw = encode(FalconForce((1.0, 2.0, 3.0)), KEY, 1, 1, 1)
    body = bytearray(raw[:-32])
    body[2] = 99  # schema id
    with pytest.raises(WireError) as e:
        decode(_retag(bytes(body)), KEY)
    assert e.value.reason == "unknown_schema"
    body = bytearray(raw[:-32])
    body[4] = FalconForce.VERSION + 1
    with pytest.raises(WireError) as e:
        decode(_retag(bytes(body)), KEY)
    assert e.value.reason == "bad_version"


def test_non_finite_values_are_refused_on_both_sides():
    with pytest.raises(WireError, match="not finite"):
        encode(ApprovedCommand((0.0, 0.0, math.nan, 0.0, 0.0, 0.0)), KEY, 1, 1, 1)
    # A NaN that another implementation put on the wire is refused by the decoder too.
    good = encode(FalconForce((1.0, 2.0, 3.0)), KEY, 1, 1, 1)
    body = bytearray(good[:-32])
    body[wire.HEADER.size : wire.HEADER.size + 8] = struct.pack("<d", math.inf)
    with pytest.raises(WireError) as e:
        decode(_retag(bytes(body)), KEY)
    assert e.value.reason == "non_finite"


@pytest.mark.parametrize(
    "msg",
    [
        ApprovedCommand((0.0,) * 5),
        OperatorCommand(1, "x" * 40),
        Event(0, 0, "K", "t" * 200),
        RobotState(0.0, (0.0,) * 6, (0.0,) * 6, -1),
    ],
)
def test_messages_that_do_not_fit_their_layout_are_refused_at_encode(msg):
    with pytest.raises(WireError):
        encode(msg, KEY, 1, 1, 1)


def test_decoder_counts_gaps_in_each_senders_sequence():
    a, b = Encoder("a", KEY), Encoder("b", KEY)
    dec = Decoder(FalconForce, KEY)
    f = FalconForce((0.0, 0.0, 0.0))
    for enc, skip in ((a, 0), (b, 0), (a, 3), (b, 0)):
        for _ in range(skip):
            enc.encode(f)  # lost on the way
        assert dec.decode(enc.encode(f)) is not None
    assert dec.missed == 3 and dec.accepted == 4


def test_schema_ids_are_unique_and_every_key_lives_under_the_prefix():
    assert len(SCHEMAS) == len({c.SCHEMA_ID for c in SCHEMAS.values()})
    keys = Keys("lab7")
    names = [n for n in dir(Keys) if isinstance(getattr(Keys, n), property)]
    values = [getattr(keys, n) for n in names]
    assert values and all(v.startswith("lab7/") for v in values)
    assert len(set(values)) == len(values)


@pytest.mark.parametrize("prefix", ["", "a/*", "/pcnl", "pcnl/", "x$y"])
def test_a_bad_prefix_is_refused(prefix):
    with pytest.raises(ValueError, match="prefix"):
        Keys(prefix)


@settings(max_examples=500)
@given(st.text(st.characters(codec="utf-8")), st.integers(0, 3 * wire.TEXT_BYTES))
def test_a_text_is_clipped_to_its_longest_prefix_that_fits_the_utf8_byte_budget(text_, max_bytes):
    clipped = wire.clip_utf8(text_, max_bytes)
    assert len(clipped.encode("utf-8")) <= max_bytes
    assert text_.startswith(clipped)
    longer = text_[: len(clipped) + 1]
    assert clipped == text_ or len(longer.encode("utf-8")) > max_bytes  # one more character would not fit


def test_an_encoder_sending_the_same_message_again_numbers_and_stamps_each_record_and_mixes_up_none():
    """A loop sends its unchanged guidance or zero force object tick after tick (the encoder reuses
    its checked payload): each record still has its own seq and stamp, and another message of the
    same schema in between is never confused with it."""
    enc = Encoder("twin-node/telemetry", KEY)
    zero, push = FalconForce((0.0, 0.0, 0.0)), FalconForce((0.0, 1.5, 0.0))
    sent = [zero, zero, push, zero, push, push, FalconForce((0.0, 0.0, 0.0))]
    records = [decode(enc.encode(m, 1000 + i), KEY, FalconForce) for i, m in enumerate(sent)]
    assert [r.message for r in records] == sent
    assert [r.seq for r in records] == list(range(1, len(sent) + 1))
    assert [r.t_mono_ns for r in records] == [1000 + i for i in range(len(sent))]


def test_a_forged_record_is_refused_by_its_tag_alone_and_a_mutable_buffer_is_always_verified_again():
    """The flood path checks the tag first (``tag_verifies``) and counts a failure as ``bad_tag``;
    ``tag_checked`` skips the second check only for the same immutable bytes."""
    good = Encoder("falcon-driver", KEY).encode(FalconForce((0.0, 1.0, 0.0)))
    forged = Encoder("falcon-driver", AuthKey.generate()).encode(FalconForce((0.0, 1.0, 0.0)))
    dec = Decoder(FalconForce, KEY)
    assert dec.tag_verifies(good) and not dec.tag_verifies(forged)
    assert dec.rejected == {"bad_tag": 1}
    assert dec.decode(good, tag_checked=True).message == FalconForce((0.0, 1.0, 0.0))
    with pytest.raises(WireError, match="tag does not verify"):
        decode(bytearray(forged), KEY, tag_checked=True)
