"""PX4's flight modes and how they travel over MAVLink.

PX4 does not use MAVLink's generic ``MAV_MODE`` values; it packs its own "main" and "sub" mode
into ``HEARTBEAT.custom_mode`` (``main << 16 | sub << 24``, from PX4's ``px4_custom_mode.h``) and
receives them unpacked in ``MAV_CMD_DO_SET_MODE`` (param1 = base mode with
``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``, param2 = main mode, param3 = sub mode).

:class:`FlightMode` names the navigation states the simulated vehicle can be in (PX4's
``vehicle_status.nav_state``); :func:`mode_from_set_mode_request` reproduces how PX4's
commander turns a DO_SET_MODE request into one of them, including its quirks (a request without
the custom-mode flag falls back to the generic base-mode bits; an unknown main mode is
acknowledged but changes nothing).

This module is the simulated vehicle's table. The agent's client decodes modes with pymavlink's
own PX4 table instead, so the two sides stay independent implementations of the protocol.
"""

from __future__ import annotations

import enum
import math

# MAV_MODE_FLAG bits of HEARTBEAT.base_mode / DO_SET_MODE param1.
MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MODE_FLAG_TEST_ENABLED = 2
MODE_FLAG_AUTO_ENABLED = 4
MODE_FLAG_GUIDED_ENABLED = 8
MODE_FLAG_STABILIZE_ENABLED = 16
MODE_FLAG_HIL_ENABLED = 32
MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MODE_FLAG_SAFETY_ARMED = 128


class MainMode(enum.IntEnum):
    """PX4_CUSTOM_MAIN_MODE."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8


class AutoSubMode(enum.IntEnum):
    """PX4_CUSTOM_SUB_MODE_AUTO (sub modes of :attr:`MainMode.AUTO`)."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6
    RTGS = 7
    FOLLOW_TARGET = 8
    PRECLAND = 9


class FlightMode(enum.Enum):
    """A PX4 navigation state, with its (main, sub) encoding and the name PX4 prints for it.

    ``manual_control`` marks modes that need stick input: the simulated vehicle has no RC, so
    (as on PX4 SITL without a joystick) it cannot arm in them and refuses to switch into them
    while armed.
    """

    MANUAL = (MainMode.MANUAL, 0, "Manual", True)
    ALTCTL = (MainMode.ALTCTL, 0, "Altitude", True)
    POSCTL = (MainMode.POSCTL, 0, "Position", True)
    ACRO = (MainMode.ACRO, 0, "Acro", True)
    STABILIZED = (MainMode.STABILIZED, 0, "Stabilized", True)
    OFFBOARD = (MainMode.OFFBOARD, 0, "Offboard", False)
    AUTO_TAKEOFF = (MainMode.AUTO, AutoSubMode.TAKEOFF, "Takeoff", False)
    AUTO_LOITER = (MainMode.AUTO, AutoSubMode.LOITER, "Hold", False)
    AUTO_MISSION = (MainMode.AUTO, AutoSubMode.MISSION, "Mission", False)
    AUTO_RTL = (MainMode.AUTO, AutoSubMode.RTL, "Return", False)
    AUTO_LAND = (MainMode.AUTO, AutoSubMode.LAND, "Land", False)
    AUTO_FOLLOW_TARGET = (MainMode.AUTO, AutoSubMode.FOLLOW_TARGET, "Follow Target", False)
    AUTO_PRECLAND = (MainMode.AUTO, AutoSubMode.PRECLAND, "Precision Land", False)

    def __init__(self, main: int, sub: int, label: str, manual_control: bool):
        self.main = int(main)
        self.sub = int(sub)
        self.label = label
        self.manual_control = manual_control

    @property
    def custom_mode(self) -> int:
        """The packed ``HEARTBEAT.custom_mode`` value (OFFBOARD = 393216)."""
        return pack_custom_mode(self.main, self.sub)


_BY_MAIN_SUB = {(m.main, m.sub): m for m in FlightMode}


def pack_custom_mode(main: int, sub: int = 0) -> int:
    """``main << 16 | sub << 24``, both as unsigned bytes."""
    return ((int(main) & 0xFF) << 16) | ((int(sub) & 0xFF) << 24)


def unpack_custom_mode(custom_mode: int) -> tuple[int, int]:
    """The (main, sub) bytes of a packed custom mode."""
    custom_mode = int(custom_mode)
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def mode_from_custom(custom_mode: int) -> FlightMode | None:
    """The flight mode a packed custom mode names, or None if PX4 has no such mode."""
    main, sub = unpack_custom_mode(custom_mode)
    return mode_from_main_sub(main, sub)


def mode_from_main_sub(main: int, sub: int) -> FlightMode | None:
    """The flight mode for an unpacked (main, sub) pair; non-AUTO modes ignore ``sub``."""
    if main != MainMode.AUTO:
        sub = 0
    return _BY_MAIN_SUB.get((main, sub))


class SetModeOutcome(enum.Enum):
    """What PX4's commander makes of a DO_SET_MODE request, before the mode's own checks."""

    MODE = "mode"  # a known mode was requested (see the returned FlightMode)
    NO_CHANGE = "no_change"  # acknowledged as ACCEPTED, but names no mode: nothing changes
    UNSUPPORTED_AUTO = "unsupported_auto"  # an AUTO sub mode PX4 rejects ("Unsupported auto mode")


def float_param_to_u8(value: float) -> int:
    """C's ``(uint8_t)float`` as PX4 applies it to command params (x86: via int, keep low byte).

    This is why a packed custom mode sent in param2 does not work: 393216.0 becomes 0.
    """
    if not math.isfinite(value):
        return 0
    return int(value) & 0xFF


def mode_from_set_mode_request(base_mode: int, main: int, sub: int) -> tuple[SetModeOutcome, FlightMode | None]:
    """Map DO_SET_MODE's (param1, param2, param3), already cast to bytes, to a requested mode.

    Mirrors PX4 Commander's DO_SET_MODE handling: with the custom-mode flag the main/sub bytes
    choose the mode (AUTO with sub 0 means MISSION, AUTO.READY and AUTO.RTGS are unsupported,
    an unknown main mode changes nothing); without it, the generic AUTO / MANUAL_INPUT /
    GUIDED / STABILIZE flags choose one.
    """
    if base_mode & MODE_FLAG_CUSTOM_MODE_ENABLED:
        if main == MainMode.AUTO:
            if sub == 0:
                return SetModeOutcome.MODE, FlightMode.AUTO_MISSION
            mode = mode_from_main_sub(main, sub)
            if mode is None:
                return SetModeOutcome.UNSUPPORTED_AUTO, None
            return SetModeOutcome.MODE, mode
        # Unknown main modes (0, RATTITUDE, > 8) fall through PX4's switch untouched.
        mode = mode_from_main_sub(main, 0)
        if mode is None:
            return SetModeOutcome.NO_CHANGE, None
        return SetModeOutcome.MODE, mode
    if base_mode & MODE_FLAG_AUTO_ENABLED:
        return SetModeOutcome.MODE, FlightMode.AUTO_MISSION
    if base_mode & MODE_FLAG_MANUAL_INPUT_ENABLED:
        if base_mode & MODE_FLAG_GUIDED_ENABLED:
            return SetModeOutcome.MODE, FlightMode.POSCTL
        if base_mode & MODE_FLAG_STABILIZE_ENABLED:
            return SetModeOutcome.MODE, FlightMode.STABILIZED
        return SetModeOutcome.MODE, FlightMode.MANUAL
    return SetModeOutcome.NO_CHANGE, None


def heartbeat_base_mode(mode: FlightMode, armed: bool) -> int:
    """HEARTBEAT.base_mode: custom mode enabled, the armed flag, and the generic flags that
    describe the mode (the same values as pymavlink's ``px4_map``: 81 for the stick modes, 65
    for ACRO, 29 for AUTO and OFFBOARD, plus 128 when armed)."""
    flags = MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        flags |= MODE_FLAG_SAFETY_ARMED
    if mode.manual_control:
        flags |= MODE_FLAG_MANUAL_INPUT_ENABLED
        if mode is not FlightMode.ACRO:
            flags |= MODE_FLAG_STABILIZE_ENABLED
    else:
        flags |= MODE_FLAG_AUTO_ENABLED | MODE_FLAG_GUIDED_ENABLED | MODE_FLAG_STABILIZE_ENABLED
    return flags
