"""The simulated PX4 endpoints' configuration: ports, stream rates, the vehicle's behaviour, the
addresses of one instance's links, and the counters of what an endpoint ignored or refused.

The defaults are PX4 SITL's: instance i's offboard API link binds 14580+i and streams to
14540+i at PX4's "onboard" rates; its ground-station link binds 18570+i and streams to 14550 at
the "normal" rates (``docs/mavlink.md``). Loadable from the ``[mavlink]`` table of ``covis sim``'s
TOML (:mod:`protocol.config`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from protocol.config import require
from sim_world.px4_telemetry import GeodeticOrigin
from sim_world.px4_vehicle_types import Px4VehicleConfig

# PX4's "onboard" (offboard API link) and "normal" (ground station link) stream rates, Hz.
ONBOARD_RATES_HZ: tuple[tuple[str, float], ...] = (
    ("HEARTBEAT", 1.0), ("SYS_STATUS", 5.0), ("EXTENDED_SYS_STATE", 5.0), ("LOCAL_POSITION_NED", 30.0),
    ("ATTITUDE", 100.0), ("ATTITUDE_QUATERNION", 50.0), ("GLOBAL_POSITION_INT", 50.0), ("GPS_RAW_INT", 10.0),
    ("HOME_POSITION", 0.5),
)
NORMAL_RATES_HZ: tuple[tuple[str, float], ...] = (
    ("HEARTBEAT", 1.0), ("SYS_STATUS", 1.0), ("EXTENDED_SYS_STATE", 1.0), ("LOCAL_POSITION_NED", 1.0),
    ("ATTITUDE", 15.0), ("ATTITUDE_QUATERNION", 10.0), ("GLOBAL_POSITION_INT", 5.0), ("GPS_RAW_INT", 1.0),
    ("HOME_POSITION", 0.5),
)
STREAMABLE = tuple(name for name, _ in ONBOARD_RATES_HZ)


@dataclass(frozen=True)
class EndpointConfig:
    """Ports, stream rates and the vehicle behaviour of the simulated PX4 endpoints.

    Vehicle i binds ``bind_host:offboard_local_port_base+i`` and first sends to
    ``client_host:offboard_remote_port_base+i``; its ground-station link (if ``gcs_enabled``)
    binds ``bind_host:gcs_local_port_base+i`` and sends to ``gcs_host:gcs_remote_port``. A local
    port base of 0 binds ephemeral ports (tests). Rates are (message name, Hz) pairs; 0 disables.
    """

    bind_host: str = "127.0.0.1"
    offboard_local_port_base: int = 14580
    client_host: str = "127.0.0.1"
    offboard_remote_port_base: int = 14540
    gcs_enabled: bool = True
    gcs_local_port_base: int = 18570
    gcs_host: str = "127.0.0.1"
    gcs_remote_port: int = 14550
    offboard_rates_hz: tuple[tuple[str, float], ...] = ONBOARD_RATES_HZ
    gcs_rates_hz: tuple[tuple[str, float], ...] = NORMAL_RATES_HZ
    geodetic_origin: GeodeticOrigin = field(default_factory=GeodeticOrigin)
    vehicle: Px4VehicleConfig = field(default_factory=Px4VehicleConfig)

    def __post_init__(self):
        for name in ("offboard_local_port_base", "offboard_remote_port_base", "gcs_local_port_base",
                     "gcs_remote_port"):
            require(0 <= getattr(self, name) <= 65535, name, "must be a UDP port (0-65535)")
        for name in ("offboard_rates_hz", "gcs_rates_hz"):
            for msg, rate in getattr(self, name):
                require(msg in STREAMABLE, name, f"{msg!r} is not a stream (known: {', '.join(STREAMABLE)})")
                require(rate >= 0, name, f"rate of {msg} must be non-negative")


@dataclass(frozen=True)
class LinkAddresses:
    """Where one endpoint's links bind and first send. ``None`` remote: wait to be contacted;
    ``None`` gcs_local: no ground-station link."""

    offboard_local: tuple[str, int]
    offboard_remote: tuple[str, int] | None
    gcs_local: tuple[str, int] | None = None
    gcs_remote: tuple[str, int] | None = None

    @classmethod
    def for_instance(cls, index: int, config: EndpointConfig) -> LinkAddresses:
        """PX4 SITL's numbering for instance ``index`` (ephemeral local ports when a base is 0)."""
        def local(base: int) -> tuple[str, int]:
            return (config.bind_host, base + index if base else 0)
        return cls(
            offboard_local=local(config.offboard_local_port_base),
            offboard_remote=(config.client_host, config.offboard_remote_port_base + index),
            gcs_local=local(config.gcs_local_port_base) if config.gcs_enabled else None,
            gcs_remote=(config.gcs_host, config.gcs_remote_port) if config.gcs_enabled else None,
        )


@dataclass
class EndpointCounters:
    """What the endpoint ignored or refused (beyond the per-link wire counters)."""

    wrong_target: int = 0  # commands / setpoints / requests addressed to another system or component
    bad_type_mask: int = 0  # SET_POSITION_TARGET_LOCAL_NED refused for its type mask or values
    unsupported_frame: int = 0  # SET_POSITION_TARGET_LOCAL_NED in a frame PX4 does not take
    setpoints: int = 0  # accepted setpoints
    commands: int = 0
    unsupported_commands: int = 0
    absurd_commands: int = 0  # commands refused for infinite or absurd parameters (DENIED)
    bad_params: int = 0  # PARAM_SET refused (wrong type, non-finite or out-of-range value)
    ignored_messages: int = 0  # valid messages the endpoint has no use for
    before_boot: int = 0  # datagrams that arrived before the simulated autopilot was up
    send_errors: int = 0
    handler_errors: int = 0  # exceptions caught while handling a message (logged)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)
