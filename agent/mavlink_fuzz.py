"""Random and mutated MAVLink datagrams for fuzzing both ends of an offboard link.

:class:`MavlinkFuzzer` produces UDP datagrams that a MAVLink endpoint must ignore (and count)
without crashing, stalling or obeying: ``FuzzSide.VEHICLE`` makes what a malicious or broken
*client* could send to a vehicle (PX4, or :class:`sim_world.mavlink_endpoint.SimVehicleEndpoint`),
``FuzzSide.CLIENT`` what a broken or hostile *vehicle-like sender* could send to a client
(:class:`agent.offboard_client.OffboardClient`). Kinds (:class:`FuzzKind`):

* ``GARBAGE``: random bytes, sometimes starting with a MAVLink 1/2 start-of-frame marker;
* ``TRUNCATED``: a valid frame cut short;
* ``BIT_FLIP``: a valid frame with one to three flipped bits (the CRC must catch them);
* ``WRONG_SYSTEM``: valid frames for another system: commands and setpoints addressed to
  another vehicle or component (VEHICLE), telemetry from another system (CLIENT);
* ``ABSURD``: valid frames for the right system with NaN, infinite or absurd values: arm/disarm
  with a param1 that is neither 0 nor 1, infinite command parameters, takeoff to 1e30 m,
  setpoints 1e30 m away or at 5 km/s, non-finite parameter values (VEHICLE); positions,
  attitudes and home positions that are NaN, infinite or 1e30 m away (CLIENT);
* ``BAD_MASK`` (VEHICLE only): setpoints with finite values but type masks or frames PX4 refuses
  (nothing commanded, x without y, FORCE with an acceleration, unsupported frames);
* ``FLOOD``: one datagram packed with as many valid frames for another system as fit.

Every datagram is something a correct endpoint must refuse: the generator never produces a
command, setpoint or telemetry value that a correct endpoint should act on (bit flips are made
only in frames that are themselves to be refused). MAVLink 1 and 2 framings are mixed. The
stream is a pure function of the injected ``numpy.random.Generator``.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from agent.mavlink_frames import (
    FORCE_SET,
    IGNORE_ACCELERATION,
    IGNORE_POSITION,
    IGNORE_VELOCITY,
    IGNORE_Y,
    IGNORE_YAW,
    IGNORE_YAW_RATE,
    MAV_FRAME_LOCAL_NED,
)
from agent.mavlink_wire import MavlinkCodec

_MAX_DATAGRAM = 1400
_INF = math.inf
_NAN = math.nan
_ABSURD_FLOATS = (_INF, -_INF, 1e30, -1e30)
_ARM_NOT_0_OR_1 = (_NAN, _INF, -_INF, 2.0, -1.0, 1e30, 0.5e9)
# MAV_FRAME values PX4's SET_POSITION_TARGET_LOCAL_NED handler does not take here.
_UNSUPPORTED_FRAMES = (0, 2, 3, 5, 6, 7, 9, 10, 11, 20, 200)


class FuzzSide(enum.Enum):
    """Which end the datagrams are for."""

    VEHICLE = "vehicle"  # what a client could send to a vehicle
    CLIENT = "client"  # what could arrive at a client


class FuzzKind(enum.Enum):
    GARBAGE = "garbage"
    TRUNCATED = "truncated"
    BIT_FLIP = "bit_flip"
    WRONG_SYSTEM = "wrong_system"
    ABSURD = "absurd"
    BAD_MASK = "bad_mask"
    FLOOD = "flood"


@dataclass(frozen=True)
class FuzzDatagram:
    kind: FuzzKind
    data: bytes


def kinds_for(side: FuzzSide) -> tuple[FuzzKind, ...]:
    """The kinds that make sense for ``side`` (no type masks arrive at a client)."""
    return tuple(k for k in FuzzKind if not (side is FuzzSide.CLIENT and k is FuzzKind.BAD_MASK))


class MavlinkFuzzer:
    """Datagrams a correct endpoint on ``side`` must ignore (see the module docstring).

    ``vehicle_system`` / ``vehicle_component``: the vehicle's ids (PX4 instance i: i+1 / 1);
    ``client_system`` / ``client_component``: the client's (255 / 191 by default). ``kinds``:
    which kinds to draw from, uniformly (default: all of :func:`kinds_for`).
    """

    def __init__(self, side: FuzzSide, rng: np.random.Generator, *, vehicle_system: int = 1,
                 vehicle_component: int = 1, client_system: int = 255, client_component: int = 191,
                 kinds: tuple[FuzzKind, ...] | None = None):
        self.side = side
        self.rng = rng
        self.vehicle = (vehicle_system, vehicle_component)
        self.client = (client_system, client_component)
        self.kinds = tuple(kinds) if kinds is not None else kinds_for(side)
        if side is FuzzSide.CLIENT and FuzzKind.BAD_MASK in self.kinds:
            raise ValueError("kinds: BAD_MASK is for the vehicle side only")
        self._codecs: dict[tuple[int, int], MavlinkCodec] = {}
        self._check = MavlinkCodec(1, 1)  # decodes candidate bit flips
        self._makers: dict[FuzzKind, Callable[[], bytes]] = {
            FuzzKind.GARBAGE: self._garbage, FuzzKind.TRUNCATED: self._truncated, FuzzKind.BIT_FLIP: self._bit_flip,
            FuzzKind.WRONG_SYSTEM: self._wrong_system, FuzzKind.ABSURD: self._absurd,
            FuzzKind.BAD_MASK: self._bad_mask, FuzzKind.FLOOD: self._flood,
        }

    # --- public ---------------------------------------------------------------------------

    def datagram(self, kind: FuzzKind | None = None) -> FuzzDatagram:
        kind = kind or self.kinds[int(self.rng.integers(len(self.kinds)))]
        return FuzzDatagram(kind, self._makers[kind]())

    def stream(self, n: int) -> Iterator[FuzzDatagram]:
        for _ in range(n):
            yield self.datagram()

    # --- framing --------------------------------------------------------------------------

    def _codec(self, ids: tuple[int, int]) -> MavlinkCodec:
        codec = self._codecs.get(ids)
        if codec is None:
            codec = self._codecs[ids] = MavlinkCodec(*ids)
        return codec

    def _pack(self, ids: tuple[int, int], build: Callable) -> bytes:
        codec = self._codec(ids)
        v1 = bool(self.rng.random() < 0.3)
        return codec.pack(build(codec.mav), mavlink1=v1)

    def _other_system(self, own: int) -> int:
        s = int(self.rng.integers(1, 256))
        return s if s != own else (own % 255) + 1

    def _choice(self, values):
        return values[int(self.rng.integers(len(values)))]

    # --- frames to refuse -----------------------------------------------------------------

    def _refusable_frame(self) -> bytes:
        """One valid frame of a kind that must be refused (for truncation and bit flips)."""
        return self._wrong_system_frame() if self.rng.random() < 0.5 else self._absurd_frame()

    def _wrong_system_frame(self) -> bytes:
        if self.side is FuzzSide.CLIENT:
            ids = (self._other_system(self.vehicle[0]), 1)
            return self._pack(ids, self._telemetry_builder(sane=True))
        # Addressed to another vehicle, or to another component of ours (never to 0: broadcast).
        if self.rng.random() < 0.8:
            target = (self._other_system(self.vehicle[0]), self.vehicle[1])
        else:
            comp = int(self.rng.integers(2, 256))
            target = (self.vehicle[0], comp)
        return self._pack(self.client, self._request_builder(target))

    def _request_builder(self, target: tuple[int, int]) -> Callable:
        """A sane request (arm, disarm, land, takeoff, mode, setpoint, parameters) for ``target``
        (SET_MODE only when ``target`` is another system: it carries no component)."""
        ts, tc = target
        x, y, z = (float(v) for v in self.rng.uniform(-5.0, 5.0, 3))
        options = (
            lambda m: m.command_long_encode(ts, tc, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0.0, 21196.0, 0, 0, 0, 0,
                                            0),
            lambda m: m.command_long_encode(ts, tc, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0, 0, 0, 0, 0, 0, 0),
            lambda m: m.command_long_encode(ts, tc, mavlink2.MAV_CMD_NAV_LAND, 0, 0, 0, 0, _NAN, _NAN, _NAN, _NAN),
            lambda m: m.command_long_encode(ts, tc, mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, _NAN, _NAN, _NAN, 10.0),
            lambda m: m.command_long_encode(ts, tc, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1.0, 4.0, 6.0, 0, 0, 0, 0),
            lambda m: m.command_int_encode(ts, tc, 0, mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0, 0, 0, 0, 0, 0, 0,
                                           0.0),
            lambda m: m.set_position_target_local_ned_encode(0, ts, tc, MAV_FRAME_LOCAL_NED,
                                                             IGNORE_VELOCITY | IGNORE_ACCELERATION | IGNORE_YAW_RATE,
                                                             x, y, z, 0, 0, 0, 0, 0, 0, 0.0, 0.0),
            lambda m: m.set_mode_encode(ts, 1, 4 << 16 | 6 << 24),
            lambda m: m.param_set_encode(ts, tc, b"COM_OF_LOSS_T", 0.1, mavlink2.MAV_PARAM_TYPE_REAL32),
            lambda m: m.param_request_list_encode(ts, tc),
        )
        if ts == self.vehicle[0]:
            options = options[:7] + options[8:]
        return self._choice(options)

    def _telemetry_builder(self, *, sane: bool) -> Callable:
        """Vehicle telemetry: sane values (for another system), or absurd ones (for ours)."""
        r = self.rng
        if sane:
            p = [float(v) for v in r.uniform(-50, 50, 3)]
            options = (
                lambda m: m.heartbeat_encode(2, 12, int(r.integers(0, 256)), int(r.integers(0, 2**32)), 4),
                lambda m: m.local_position_ned_encode(0, *p, 0.0, 0.0, 0.0),
                lambda m: m.attitude_quaternion_encode(0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                lambda m: m.extended_sys_state_encode(0, int(r.integers(0, 5))),
                lambda m: m.command_ack_encode(int(r.integers(0, 1000)), int(r.integers(0, 10)), 0, 0, *self.client),
                lambda m: m.statustext_encode(int(r.integers(0, 8)), b"Failsafe activated", 0, 0),
            )
            return self._choice(options)
        bad = float(self._choice((*_ABSURD_FLOATS, _NAN)))
        k = int(r.integers(3))
        pos = [0.0, 0.0, 0.0]
        pos[k] = bad
        options = (
            lambda m: m.local_position_ned_encode(0, *pos, 0.0, 0.0, 0.0),
            lambda m: m.local_position_ned_encode(0, 0.0, 0.0, 0.0, *pos),
            lambda m: m.attitude_quaternion_encode(0, *pos, 0.0, 0.0, 0.0, 0.0),  # no rotation, NaN or 1e30 long
            lambda m: m.attitude_quaternion_encode(0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, bad),
            lambda m: m.home_position_encode(0, 0, 0, *pos, [1, 0, 0, 0], 0, 0, 0),
        )
        return self._choice(options)

    def _absurd_frame(self) -> bytes:
        if self.side is FuzzSide.CLIENT:
            return self._pack(self.vehicle, self._telemetry_builder(sane=False))
        ts, tc = self.vehicle
        r = self.rng
        bad = float(self._choice(_ABSURD_FLOATS))
        inf = float(self._choice((_INF, -_INF)))
        params = [0.0] * 7
        params[int(r.integers(7))] = inf
        huge = [float(v) for v in r.choice([1e30, -1e30, 1e6, -1e6], 3)]  # beyond any flight
        fast = [float(v) for v in r.choice([5e3, -5e3, 1e30], 3)]
        commandable = (mavlink2.MAV_CMD_NAV_LAND, mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                       mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink2.MAV_CMD_REQUEST_MESSAGE)
        not_pos = IGNORE_VELOCITY | IGNORE_ACCELERATION | IGNORE_YAW | IGNORE_YAW_RATE
        not_vel = IGNORE_POSITION | IGNORE_ACCELERATION | IGNORE_YAW | IGNORE_YAW_RATE
        options = (
            lambda m: m.command_long_encode(ts, tc, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                            float(self._choice(_ARM_NOT_0_OR_1)), 21196.0, 0, 0, 0, 0, 0),
            lambda m: m.command_long_encode(ts, tc, self._choice(commandable), 0, *params),
            lambda m: m.command_long_encode(ts, tc, mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, _NAN, _NAN, _NAN, bad),
            lambda m: m.command_int_encode(ts, tc, 0, mavlink2.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0, inf),
            lambda m: m.set_position_target_local_ned_encode(0, ts, tc, MAV_FRAME_LOCAL_NED, not_pos, *huge,
                                                             0, 0, 0, 0, 0, 0, 0.0, 0.0),
            lambda m: m.set_position_target_local_ned_encode(0, ts, tc, MAV_FRAME_LOCAL_NED, not_vel, 0, 0, 0,
                                                             *fast, 0, 0, 0, 0.0, 0.0),
            lambda m: m.set_position_target_local_ned_encode(0, ts, tc, MAV_FRAME_LOCAL_NED,
                                                             IGNORE_VELOCITY | IGNORE_ACCELERATION | IGNORE_YAW_RATE,
                                                             0.0, 0.0, -1.0, 0, 0, 0, 0, 0, 0, bad, 0.0),
            lambda m: m.param_set_encode(ts, tc, b"COM_OF_LOSS_T", float(self._choice((_NAN, _INF, -_INF))),
                                         mavlink2.MAV_PARAM_TYPE_REAL32),
            lambda m: m.param_set_encode(ts, tc, b"COM_OF_LOSS_T", 0.1, mavlink2.MAV_PARAM_TYPE_INT32),  # wrong type
        )
        return self._pack(self.client, self._choice(options))

    # --- the kinds ------------------------------------------------------------------------

    def _garbage(self) -> bytes:
        r = self.rng
        data = bytearray(r.integers(0, 256, int(r.integers(1, 300)), dtype=np.uint8).tobytes())
        if r.random() < 0.5:
            data[0] = 0xFD if r.random() < 0.5 else 0xFE  # looks like the start of a frame
        return bytes(data)

    def _truncated(self) -> bytes:
        frame = self._refusable_frame()
        return frame[:int(self.rng.integers(1, len(frame)))]

    def _bit_flip(self) -> bytes:
        # Flips that still decode (one in a few hundred: a flipped length byte can land a new
        # frame boundary on a matching CRC) are drawn again: this kind tests the framing layer.
        for _ in range(16):
            data = bytearray(self._refusable_frame())
            for _ in range(int(self.rng.integers(1, 4))):
                bit = int(self.rng.integers(len(data) * 8))
                data[bit // 8] ^= 1 << (bit % 8)
            if not self._check.decode_datagram(bytes(data)):
                return bytes(data)
        return bytes(data[: len(data) // 2])

    def _wrong_system(self) -> bytes:
        return self._wrong_system_frame()

    def _absurd(self) -> bytes:
        return self._absurd_frame()

    def _bad_mask(self) -> bytes:
        ts, tc = self.vehicle
        r = self.rng
        x, y, z = (float(v) for v in r.uniform(-3.0, 3.0, 3))
        rest = IGNORE_VELOCITY | IGNORE_ACCELERATION | IGNORE_YAW | IGNORE_YAW_RATE
        options = (
            (MAV_FRAME_LOCAL_NED, 0x0DFF),  # every axis ignored: nothing commanded
            (MAV_FRAME_LOCAL_NED, rest | IGNORE_Y),  # x without y
            (MAV_FRAME_LOCAL_NED, IGNORE_POSITION | IGNORE_VELOCITY | FORCE_SET),  # force with an acceleration
            (int(self._choice(_UNSUPPORTED_FRAMES)), rest),  # a frame PX4 does not take here
        )
        frame, mask = options[int(r.integers(len(options)))]
        return self._pack(self.client, lambda m: m.set_position_target_local_ned_encode(
            0, ts, tc, frame, mask, x, y, z, 0.1, 0.1, 0.0, 0.2, 0.2, 0.0, 0.0, 0.0))

    def _flood(self) -> bytes:
        out = bytearray()
        while True:
            frame = self._wrong_system_frame()
            if len(out) + len(frame) > _MAX_DATAGRAM:
                return bytes(out)
            out += frame
