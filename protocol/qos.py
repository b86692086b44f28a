"""Publication QoS per message kind, and the per-key publish rate limiter.

Everything covis publishes is periodic state: a newer sample replaces an older one, so losing
one is harmless while waiting for one is not. Hence, for every kind:

- congestion control DROP (configurable, see ``TransportConfig.congestion``): when a link's
  queue is full the publisher drops the sample instead of waiting, so a slow or stalled
  receiver can neither stall the publisher nor make Zenoh close the link;
- reliability RELIABLE: on TCP/TLS links this costs nothing extra, and a best-effort link
  would lose a whole 100 kB-1 MB map with any one of its fragments;
- priorities order the per-priority queues of each link, so a large feature map never delays
  a small trajectory on the same link:

  ============ ================ ======= =================================================
  kind         priority         express why
  ============ ================ ======= =================================================
  trajectory   INTERACTIVE_HIGH yes     neighbours avoid collisions with it; ~0.3 kB
  vio          DATA_HIGH        yes     the agent's state estimate; drives control
  status       DATA             no      1 Hz, small, not time critical
  depth        DATA             no      one image per planning step
  features     DATA_LOW         no      large; must not hold back trajectories
  truth        BACKGROUND       no      evaluation only
  ============ ================ ======= =================================================

  ``express`` sends a sample at once instead of waiting to batch it with others (useful for
  small latency-critical samples; a large sample fills its batches by itself anyway).

The rate limiter is a token bucket per key, fed with time as an argument (no clock inside).
"""

from __future__ import annotations

from typing import NamedTuple

import zenoh

from protocol.messages import MessageKind
from protocol.zenoh_config import Congestion, RateLimits


class PublicationQos(NamedTuple):
    """Zenoh publisher settings of one message kind (a tuple: Zenoh's enums are unhashable)."""

    priority: zenoh.Priority
    express: bool
    reliability: zenoh.Reliability = zenoh.Reliability.RELIABLE


KIND_QOS: dict[MessageKind, PublicationQos] = {
    MessageKind.TRAJECTORY: PublicationQos(zenoh.Priority.INTERACTIVE_HIGH, express=True),
    MessageKind.VIO: PublicationQos(zenoh.Priority.DATA_HIGH, express=True),
    MessageKind.STATUS: PublicationQos(zenoh.Priority.DATA, express=False),
    MessageKind.DEPTH: PublicationQos(zenoh.Priority.DATA, express=False),
    MessageKind.FEATURES: PublicationQos(zenoh.Priority.DATA_LOW, express=False),
    MessageKind.TRUTH: PublicationQos(zenoh.Priority.BACKGROUND, express=False),
}

ZENOH_CONGESTION = {Congestion.DROP: zenoh.CongestionControl.DROP, Congestion.BLOCK: zenoh.CongestionControl.BLOCK}


class TokenBucket:
    """Allow at most ``rate_hz`` events per second on average, ``burst`` back to back.

    ``rate_hz == 0`` allows everything. Starts full. Time is an argument (``now_ns``, any
    monotonic clock in nanoseconds); a clock that goes backwards refills nothing. Credit is
    kept in integer nanoseconds, so an event exactly one period after the last is allowed.
    """

    __slots__ = ("_credit_ns", "_last_ns", "_period_ns", "burst", "rate_hz")

    def __init__(self, rate_hz: float, burst: int):
        if not rate_hz >= 0 or burst < 1:
            raise ValueError("rate_hz must be >= 0 and burst >= 1")
        self.rate_hz = float(rate_hz)
        self.burst = int(burst)
        self._period_ns = round(1e9 / rate_hz) if rate_hz > 0 else 0
        self._credit_ns = self.burst * self._period_ns
        self._last_ns: int | None = None

    def allow(self, now_ns: int) -> bool:
        if self._period_ns == 0:
            return True
        if self._last_ns is None or now_ns > self._last_ns:
            if self._last_ns is not None:
                self._credit_ns = min(self.burst * self._period_ns, self._credit_ns + now_ns - self._last_ns)
            self._last_ns = now_ns
        if self._credit_ns >= self._period_ns:
            self._credit_ns -= self._period_ns
            return True
        return False


def bucket_for(kind: MessageKind, limits: RateLimits) -> TokenBucket:
    return TokenBucket(limits.rate_hz(kind), limits.burst)
