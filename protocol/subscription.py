"""The receiving side of a covis transport: a subscription's worker thread, and presence.

:class:`Subscription` owns one Zenoh subscriber with a bounded channel and the covis daemon
thread that drains it; :class:`PresenceWatch` turns liveliness samples into joins and leaves.
Both are created by :class:`protocol.transport.Transport` (see its module docstring for the
threading rules).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import zenoh

from protocol.errors import InputError, KeyExprError
from protocol.keys import parse_key

if TYPE_CHECKING:
    from protocol.transport import Transport

log = logging.getLogger("covis.transport")


class Subscription:
    """One covis subscription: a Zenoh subscriber with a bounded channel and a worker thread.

    The worker drains the channel and calls ``handle(sample)``; it ends when the subscriber
    is undeclared (``close()``, or closing the transport). The worker is a daemon thread that
    covis owns (Zenoh's own Python callback threads are not daemons, so a process that forgot
    to close its transport could never exit).
    """

    def __init__(self, key: str, label: str, zsub: zenoh.Subscriber, handle: Callable[[zenoh.Sample], None]):
        self.key = key
        self.label = label
        self._zsub = zsub
        self._handle = handle
        self._thread = threading.Thread(target=self._run, name=f"covis-sub-{label}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        handler = self._zsub.handler
        while True:
            try:
                sample = handler.recv()
            except zenoh.ZError:  # the channel is closed: the subscriber was undeclared
                return
            try:
                self._handle(sample)
            except Exception:  # never let one sample end the subscription
                log.exception("internal error while handling a %s sample", self.label)

    def close(self, timeout_s: float = 2.0) -> None:
        """Undeclare the subscriber and wait (up to ``timeout_s``) for the worker to finish."""
        try:
            self._zsub.undeclare()
        except zenoh.ZError:
            pass
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class PresenceWatch:
    """A liveliness subscription reporting joins and leaves of swarm agents (thread-safe)."""

    def __init__(self, transport: Transport, on_join: Callable[[str], Any], on_leave: Callable[[str], Any]):
        self._transport = transport
        self._on_join, self._on_leave = on_join, on_leave
        self._present: set[str] = set()
        self._lock = threading.Lock()
        self._sub: Subscription | None = None

    def attach(self, sub: Subscription) -> None:
        self._sub = sub

    def start(self) -> None:
        if self._sub is not None:
            self._sub.start()

    def present(self) -> set[str]:
        with self._lock:
            return set(self._present)

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            parsed = parse_key(str(sample.key_expr))
            if parsed.kind != "alive" or parsed.agent is None:
                raise KeyExprError("key", f"{sample.key_expr} is not a liveliness key")
        except InputError as err:
            self._transport._drop("presence", "KeyExprError:key", str(err))
            return
        agent, joined = parsed.agent, sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            if joined == (agent in self._present):
                return  # a duplicate report (history and live declaration overlap)
            (self._present.add if joined else self._present.discard)(agent)
        try:
            (self._on_join if joined else self._on_leave)(agent)
        except Exception:
            self._transport._count_once("callback_errors", "presence", "presence callback raised", exc_info=True)

    def close(self) -> None:
        if self._sub is not None:
            self._sub.close()
            self._sub = None
