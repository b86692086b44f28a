"""MAVLink framing: datagrams and streams, bad input skipped and counted, never raising."""

from __future__ import annotations

import numpy as np

from agent.mavlink_wire import MavlinkCodec

SENDER = MavlinkCodec(1, 1)


def _frames():
    mav = SENDER.mav
    return [
        SENDER.pack(mav.heartbeat_encode(2, 12, 129, 6 << 16, 4)),
        SENDER.pack(mav.heartbeat_encode(2, 12, 1, 4 << 16 | 3 << 24, 3), mavlink1=True),
        SENDER.pack(mav.statustext_encode(6, b"Takeoff detected")),
        SENDER.pack(mav.local_position_ned_encode(1000, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3)),
    ]


def test_datagram_with_several_frames_v1_and_v2():
    rx = MavlinkCodec(255, 190)
    msgs = rx.decode_datagram(b"".join(_frames()))
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "HEARTBEAT", "STATUSTEXT", "LOCAL_POSITION_NED"]
    assert msgs[0].custom_mode == 393216 and msgs[1].custom_mode == (4 << 16 | 3 << 24)
    assert msgs[2].text == "Takeoff detected"
    assert msgs[3].z == -3.0
    assert rx.counters.messages == 4 and rx.counters.malformed_datagrams == 0


def test_garbage_truncation_and_bad_crc_are_counted_and_skipped():
    rx = MavlinkCodec(255, 190)
    f = _frames()
    msgs = rx.decode_datagram(b"\x00\x01noise" + f[0] + f[2][:-3])
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"]
    assert rx.counters.garbage_bytes == 7 and rx.counters.truncated_frames == 1
    bad = bytearray(f[0])
    bad[-1] ^= 0xFF
    msgs = rx.decode_datagram(bytes(bad) + f[3])
    assert [m.get_type() for m in msgs] == ["LOCAL_POSITION_NED"]
    assert rx.counters.bad_frames == 1
    assert rx.counters.malformed_datagrams == 2
    # A truncated frame does not spoil the next datagram.
    assert [m.get_type() for m in rx.decode_datagram(f[0])] == ["HEARTBEAT"]


def test_unknown_message_and_incompat_flags():
    rx = MavlinkCodec(255, 190)
    frame = bytearray(_frames()[0])
    frame[7:10] = (0x34, 0x12, 0x00)  # msg id 0x1234: not in common (CRC is then wrong too)
    rx.decode_datagram(bytes(frame))
    assert rx.counters.messages == 0
    frame = bytearray(_frames()[0])
    frame[2] = 0x02  # an incompatibility flag nobody knows: must be dropped
    assert rx.decode_datagram(bytes(frame)) == []
    assert rx.counters.bad_frames >= 1


def test_signed_frame_is_framed_by_its_signature_length():
    tx = MavlinkCodec(3, 1)
    tx.mav.signing.secret_key = bytes(32)
    tx.mav.signing.link_id = 0
    tx.mav.signing.timestamp = 1
    tx.mav.signing.sign_outgoing = True
    signed = tx.pack(tx.mav.heartbeat_encode(2, 12, 0, 0, 3))
    assert signed[2] & 1 and len(signed) == 12 + 9 + 13
    rx = MavlinkCodec(255, 190)
    msgs = rx.decode_datagram(signed + _frames()[3])
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "LOCAL_POSITION_NED"]


def test_stream_chunks_give_the_same_messages_as_datagrams(rng):
    data = b"".join(_frames() * 5)
    whole = [m.get_type() for m in MavlinkCodec(255, 190).decode_datagram(data)]
    rx = MavlinkCodec(255, 190)
    out = []
    i = 0
    while i < len(data):
        n = int(rng.integers(1, 40))
        out += [m.get_type() for m in rx.feed_stream(data[i:i + n])]
        i += n
    assert out == whole and len(out) == 20


def test_random_and_mutated_datagrams_never_raise(rng):
    rx = MavlinkCodec(255, 190)
    valid = b"".join(_frames())
    for _ in range(3000):
        if rng.random() < 0.5:
            data = rng.integers(0, 256, size=int(rng.integers(0, 300)), dtype=np.uint8).tobytes()
        else:
            buf = bytearray(valid)
            for _ in range(int(rng.integers(1, 6))):
                buf[int(rng.integers(0, len(buf)))] = int(rng.integers(0, 256))
            data = bytes(buf[: int(rng.integers(0, len(buf) + 1))])
        for msg in rx.decode_datagram(data):
            assert msg.get_type()  # every returned message is a decoded, CRC-checked one
        rx.feed_stream(data)
    c = rx.counters
    assert c.datagrams == 6000 and c.malformed_datagrams > 1000


def test_sequence_numbers_advance():
    tx = MavlinkCodec(1, 1)
    rx = MavlinkCodec(255, 190)
    seqs = [rx.decode_datagram(tx.pack(tx.mav.heartbeat_encode(2, 12, 0, 0, 3)))[0].get_seq() for _ in range(300)]
    assert seqs[:3] == [0, 1, 2] and seqs[256] == 0
