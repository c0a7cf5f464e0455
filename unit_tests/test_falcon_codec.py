"""The 16-byte frame codec against falcon-protocol.md section 3.6, plus properties."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.falcon import codec
from drivers.falcon.codec import Buttons, CodecError, CommandFlags, FrameReader

int16 = st.integers(-32768, 32767)

COMMAND_VECTORS = [
    ((0, 0, 0), 0x00, b"<AAAAAAAAAAAAAA>"),
    ((0, 0, 0), 0x03, b"<AAAAAAAAAAAADA>"),
    ((100, -100, 4095), 0x09, bytes.fromhex("3c 45 47 41 41 4d 4a 50 50 50 50 50 41 4a 41 3e")),
    ((-1, 1, -32768), 0x04, bytes.fromhex("3c 50 50 50 50 42 41 41 41 41 41 41 49 45 41 3e")),
]

REPLY_VECTORS = [
    ((0, 0, 0), 0, 0, bytes([0x3C] + [0x41] * 14 + [0x3E])),
    ((-516, -516, -516), Buttons.PLUS, 0x7, bytes.fromhex("3c 4d 50 4e 50 4d 50 4e 50 4d 50 4e 50 b2 41 3e")),
    ((1447, -1447, 32767), Buttons.MINUS, 0x3, bytes.fromhex("3c 48 4b 46 41 4a 46 4b 50 50 50 50 48 79 41 3e")),
    ((336, 336, 336), Buttons.CENTER, 0x7, bytes.fromhex("3c 41 46 42 41 41 46 42 41 41 46 42 41 b5 41 3e")),
]

# host->device frames captured from Novint's own driver (translate_packet.py), section 3.6
NOVINT_CAPTURES = [
    (b"<PPPACEPACMPAEA>", (4095, 3906, 4034)),
    (b"<AMKAMNKAIELAEA>", (2752, 2780, 2888)),
    (b"<PBFANKFAGPFAEA>", (1311, 1453, 1526)),
    (b"<FJCALNCAOPCAEA>", (661, 731, 766)),
    (b"<MKEPLBAABKDAEA>", (-2900, 27, 929)),
    (b"<PIBABPDPPGEAEA>", (399, -3087, 1135)),
    (b"<PLPPIIAABGPPEA>", (-65, 136, -159)),
    (b"<JFNPBOJAKLIPEA>", (-679, 2529, -1862)),
    (b"<BLJADGNPFGJPEA>", (2481, -669, -1691)),
]


@pytest.mark.parametrize("motors, flags, frame", COMMAND_VECTORS)
def test_command_frames_match_the_reference_vectors(motors, flags, frame):
    assert codec.encode_command(motors, flags) == frame
    assert codec.decode_command(frame) == codec.Command(motors, flags)


@pytest.mark.parametrize("encoders, buttons, homing, frame", REPLY_VECTORS)
def test_reply_frames_match_the_reference_vectors(encoders, buttons, homing, frame):
    assert codec.encode_reply(encoders, buttons, homing) == frame
    r = codec.decode_reply(frame)
    assert (r.encoders, r.buttons, r.homing) == (encoders, int(buttons), homing)
    assert r.homed == (homing == 7)


@pytest.mark.parametrize("frame, motors", NOVINT_CAPTURES)
def test_novint_driver_captures_decode_to_their_motor_values_with_the_blue_led(frame, motors):
    cmd = codec.decode_command(frame)
    assert cmd.motors == motors
    assert cmd.flags == CommandFlags.BLUE


def test_worked_example_decodes_as_negative_like_the_code_not_the_comment():
    # '<JFKP' is 0xFA59 = -1447 as int16 (section 3.2)
    assert codec.decode_command(b"<JFKPAAAAAAAAAA>").motors[0] == -1447


@settings(max_examples=200, deadline=None)
@given(st.tuples(int16, int16, int16), st.integers(0, 15))
def test_any_command_round_trips(motors, flags):
    frame = codec.encode_command(motors, flags)
    assert len(frame) == 16 and frame[0] == 0x3C and frame[15] == 0x3E
    assert codec.decode_command(frame) == codec.Command(motors, flags)


@settings(max_examples=200, deadline=None)
@given(st.tuples(int16, int16, int16), st.integers(0, 15), st.integers(0, 7))
def test_any_reply_round_trips(encoders, buttons, homing):
    r = codec.decode_reply(codec.encode_reply(encoders, buttons, homing))
    assert (r.encoders, r.buttons, r.homing) == (encoders, buttons, homing)


@pytest.mark.parametrize("motors", [(32768, 0, 0), (0, -32769, 0), (0, 0, 100000)])
def test_out_of_range_motor_command_is_refused_instead_of_wrapping(motors):
    with pytest.raises(CodecError, match="outside int16"):
        codec.encode_command(motors, 0)


def test_bad_flags_and_non_int_values_are_refused():
    with pytest.raises(CodecError, match="nibble"):
        codec.encode_command((0, 0, 0), 16)
    with pytest.raises(CodecError, match="must be an int"):
        codec.encode_command((0.5, 0, 0), 0)
    with pytest.raises(CodecError, match="3 motor"):
        codec.encode_command((0, 0), 0)


@pytest.mark.parametrize(
    "frame, message",
    [
        (b"<AAAAAAAAAAAAAA", "15 bytes"),
        (b"(AAAAAAAAAAAAAA>", "start with '<'"),
        (b"<AAAAAZAAAAAAAA>", "byte 6"),
        (bytes([0x3C] + [0x41] * 12 + [0xC1, 0x41, 0x3E]), "byte 13"),
    ],
)
def test_malformed_reply_is_rejected_with_the_reason(frame, message):
    with pytest.raises(CodecError, match=message):
        codec.decode_reply(frame)


def _stream():
    return [codec.encode_reply((i * 7, -i, 1000 - i), i % 16, i % 8) for i in range(12)]


@settings(max_examples=100, deadline=None)
@given(st.lists(st.integers(1, 40), min_size=1, max_size=30))
def test_reader_reassembles_frames_from_any_split_of_the_stream(cuts):
    frames = _stream()
    data = b"".join(frames)
    reader, got, pos = FrameReader(), [], 0
    for c in cuts:
        got += reader.feed(data[pos : pos + c])
        pos += c
    got += reader.feed(data[pos:])
    assert got == [codec.decode_reply(f) for f in frames]
    assert reader.discarded_bytes == 0


@settings(max_examples=100, deadline=None)
@given(st.lists(st.binary(max_size=20), min_size=12, max_size=12))
def test_reader_resynchronises_after_garbage_between_frames(junk):
    frames = _stream()
    # junk may itself contain '<' and '>' bytes; it is made of values that cannot form a valid frame
    junk = [bytes(b for b in j if b not in range(0x41, 0x51)) for j in junk]
    data = b"".join(j + f for j, f in zip(junk, frames, strict=True))
    got = FrameReader().feed(data)
    assert got == [codec.decode_reply(f) for f in frames]


def test_reader_skips_a_frame_shaped_chunk_with_a_bad_body_and_counts_it():
    bad = b"<AAAAAAZAAAAAAA>"
    good = codec.encode_reply((1, 2, 3))
    reader = FrameReader()
    assert reader.feed(bad + good) == [codec.decode_reply(good)]
    assert reader.malformed_frames == 1
    assert reader.discarded_bytes == 16


def test_reader_keeps_a_partial_tail_for_the_next_read():
    good = codec.encode_reply((5, 6, 7), 1, 7)
    reader = FrameReader()
    assert reader.feed(b"<AB" + good[:9]) == []
    assert reader.feed(good[9:]) == [codec.decode_reply(good)]
