"""MAVLink framing for datagram and byte-stream links, with every rejection counted.

pymavlink's parser keeps one buffer across calls and resynchronises byte by byte, which is
right for a serial line but lets one truncated UDP datagram corrupt the next. Here each UDP
datagram is parsed on its own (PX4 packs several frames into one datagram; a trailing partial
frame is dropped), while stream links (TCP, serial) keep their partial tail for the next read.
Frames are decoded by pymavlink's MAVLink 2 ``common`` dialect, which also reads MAVLink 1.

Nothing here raises on bad input: malformed bytes are skipped, counted in
:class:`WireCounters` and parsing resumes at the next start-of-frame marker.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from pymavlink.dialects.v20 import common as mavlink2

MARKER_V1 = 0xFE
MARKER_V2 = 0xFD
_HEADER_V1 = 6
_HEADER_V2 = 10
_CRC_LEN = 2
_SIGNATURE_LEN = 13
_IFLAG_SIGNED = 0x01
_MAX_STREAM_BUFFER = 4096  # bytes of unparsed stream data kept before giving up on them


@dataclass
class WireCounters:
    """Counts of what arrived on one link. Mutated only by the thread that owns the link."""

    datagrams: int = 0  # reads (datagrams, or stream chunks)
    bytes: int = 0
    messages: int = 0  # frames decoded into known messages
    malformed_datagrams: int = 0  # datagrams (or chunks) holding anything but valid frames
    bad_frames: int = 0  # frames failing CRC, length or header checks
    garbage_bytes: int = 0  # bytes outside any frame
    truncated_frames: int = 0  # a frame cut off by the end of its datagram
    unknown_messages: int = 0  # valid frames of message ids outside the common dialect

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class MavlinkCodec:
    """Decode and encode MAVLink for one link (one system/component id pair when sending).

    Outgoing messages are MAVLink 2 unless ``mavlink1`` is requested per call; the sequence
    number advances per packed message as the protocol requires.
    """

    def __init__(self, system_id: int, component_id: int):
        self.mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.counters = WireCounters()
        self._stream_buf = bytearray()

    def decode_datagram(self, data: bytes) -> list:
        """All valid messages of one datagram (a complete unit: a partial frame is dropped)."""
        self.counters.datagrams += 1
        self.counters.bytes += len(data)
        msgs, _ = self._decode(data, final=True)
        return msgs

    def feed_stream(self, data: bytes) -> list:
        """All messages completed by a chunk of a byte stream (TCP, serial)."""
        self.counters.datagrams += 1
        self.counters.bytes += len(data)
        self._stream_buf.extend(data)
        msgs, consumed = self._decode(self._stream_buf, final=False)
        del self._stream_buf[:consumed]
        if len(self._stream_buf) > _MAX_STREAM_BUFFER:
            self.counters.garbage_bytes += len(self._stream_buf)
            self._stream_buf.clear()
        return msgs

    def _decode(self, buf, *, final: bool) -> tuple[list, int]:
        """Scan ``buf`` for frames; returns the decoded messages and the bytes consumed.

        A frame that fails its checks may be noise that happened to contain a marker byte, so
        scanning resumes one byte after that marker rather than trusting its length field.
        """
        c = self.counters
        msgs = []
        n = len(buf)
        i = 0
        bad = False
        while i < n:
            marker = buf[i]
            if marker != MARKER_V2 and marker != MARKER_V1:
                j = i + 1
                while j < n and buf[j] != MARKER_V2 and buf[j] != MARKER_V1:
                    j += 1
                c.garbage_bytes += j - i
                bad = True
                i = j
                continue
            length = None
            if n - i >= 3:
                length = (_HEADER_V2 if marker == MARKER_V2 else _HEADER_V1) + buf[i + 1] + _CRC_LEN
                if marker == MARKER_V2 and buf[i + 2] & _IFLAG_SIGNED:
                    length += _SIGNATURE_LEN
            if length is None or i + length > n:
                if not final:
                    break  # wait for the rest of the frame
                c.truncated_frames += 1
                bad = True
                i = n
                break
            msg = self._decode_frame(bytes(buf[i:i + length]))
            if msg is None:
                bad = True
                i += 1
                continue
            i += length
            if msg is not _UNKNOWN:
                msgs.append(msg)
        if bad:
            c.malformed_datagrams += 1
        return msgs, i

    def _decode_frame(self, frame: bytes):
        if frame[0] == MARKER_V2 and frame[2] & ~_IFLAG_SIGNED:
            self.counters.bad_frames += 1  # unknown incompatibility flags: the frame must be dropped
            return None
        try:
            msg = self.mav.decode(bytearray(frame))
        except Exception:  # pymavlink raises MAVError, struct.error and others
            self.counters.bad_frames += 1
            return None
        if isinstance(msg, mavlink2.MAVLink_unknown):
            self.counters.unknown_messages += 1
            return _UNKNOWN
        self.counters.messages += 1
        return msg

    def pack(self, msg, *, mavlink1: bool = False) -> bytes:
        """Serialize ``msg`` (from ``codec.mav.<name>_encode(...)``) and advance the sequence."""
        buf = msg.pack(self.mav, force_mavlink1=mavlink1)
        self.mav.seq = (self.mav.seq + 1) % 256
        return bytes(buf)


_UNKNOWN = object()
