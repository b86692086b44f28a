"""A thread-safe latest-value inbox: how received messages reach an agent's own loop.

Threading model. Zenoh delivers samples on its own threads; covis decodes each sample on the
subscription's worker thread (see :mod:`protocol.transport`) and calls the subscriber's
callback there. That callback must return quickly: it must never wait on the agent's loops.
:class:`LatestInbox` is such a callback. ``put`` stores the message in the slot
``(kind, agent)`` under a lock held for a dictionary assignment, replacing what was there
(latest value wins: an agent wants its neighbour's newest map, never a backlog), and wakes
the consumer through a :class:`threading.Event` and, if an asyncio loop is bound, through
``loop.call_soon_threadsafe``. The agent's loops read the slots when they run
(``latest``, ``snapshot``, ``take_new``) on their own clock.

Newest, not last. With ``keep_newest`` a slot keeps the newest message by the sender's own
order (:attr:`protocol.messages.Message.order_key`: stamp, then seq), not the last to arrive:
a message older than the one held is dropped and counted (``<kind>_out_of_order``); an equal
one (a duplicate) replaces it, as it proves the sender alive. Why: a receiver reads the slots
only at its loops' deadlines, so with "last arrival wins" anyone who replays a neighbour's
captured traffic right after each genuine message owns the slot nearly all the time. The
fault test's replayer does exactly that, and in one CI run the restarted agent read only
replays (dropped downstream as stale) for the whole flight and never realigned with the
replayed neighbour. A held message stamped more than ``max_future_ns`` ahead of the inbox
clock never blocks a later one: a sender whose clock jumped ahead is not locked out (its
future message is dropped downstream, as before).

Arrival times come from an injected clock (``time.monotonic_ns`` by default), so a consumer
can judge staleness ("no map from this neighbour for 1 s") on its local clock, independent
of the sender's.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from protocol.messages import Message, MessageKind

TRUTH_SLOT = "sim"  # GroundTruth has no sending agent; its slot is named after the simulator


@dataclass(frozen=True)
class InboxEntry:
    """The latest message of one slot, when it arrived (local clock, ns) and slot statistics.

    ``received``: messages put into this slot so far. ``superseded``: of those, how many were
    replaced before any ``take_new`` saw them (a measure of how far the consumer lags).
    """

    message: Message
    received_ns: int
    received: int
    superseded: int


def slot_agent(msg: Message) -> str:
    """The agent part of a message's slot key."""
    return getattr(msg, "agent", TRUTH_SLOT)


class LatestInbox:
    """Latest message per ``(kind, agent)``; safe to fill from any thread, read from another."""

    def __init__(self, clock: Callable[[], int] = time.monotonic_ns, keep_newest: bool = False,
                 max_future_ns: int = 0):
        """``keep_newest``: order each slot by the messages' ``order_key`` (see the module
        docstring); then ``clock`` must be the clock of the stamps (``time.time_ns`` in an agent)
        and ``max_future_ns`` the tolerated lead of a sender's clock."""
        self._clock = clock
        self._keep_newest = keep_newest
        self._max_future_ns = int(max_future_ns)
        self._counters: Counter[str] = Counter()  # messages dropped here, by kind and reason
        self._lock = threading.Lock()
        self._slots: dict[tuple[MessageKind, str], InboxEntry] = {}
        self._unseen: set[tuple[MessageKind, str]] = set()
        self._event = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._async_event: asyncio.Event | None = None

    # --- producer side (Zenoh worker threads) --------------------------------------------

    def put(self, msg: Message) -> None:
        """Store ``msg`` as the latest of its slot and wake the consumer. Never blocks for long."""
        slot = (msg.KIND, slot_agent(msg))
        now = self._clock()
        with self._lock:
            old = self._slots.get(slot)
            if old is not None and self._keep_newest and self._older_than_held(msg, old.message, now):
                self._counters[f"{msg.KIND.value}_out_of_order"] += 1
                return
            received = 1 if old is None else old.received + 1
            superseded = 0 if old is None else old.superseded + (slot in self._unseen)
            self._slots[slot] = InboxEntry(msg, now, received, superseded)
            self._unseen.add(slot)
            loop, async_event = self._loop, self._async_event
        self._event.set()
        if loop is not None and async_event is not None:
            try:
                loop.call_soon_threadsafe(async_event.set)
            except RuntimeError:  # the loop was closed: nobody is waiting any more
                pass

    def _older_than_held(self, msg: Message, held: Message, now_ns: int) -> bool:
        held_key = held.order_key
        return msg.order_key < held_key and held_key[0] <= now_ns + self._max_future_ns

    __call__ = put  # an inbox can be passed directly as a subscription callback

    # --- consumer side (the agent's loops) -----------------------------------------------

    def latest(self, kind: MessageKind, agent: str = TRUTH_SLOT) -> InboxEntry | None:
        """The latest entry of one slot, or None if nothing arrived (does not mark it seen)."""
        with self._lock:
            return self._slots.get((kind, agent))

    def snapshot(self, kind: MessageKind) -> dict[str, InboxEntry]:
        """The latest entry of every agent for ``kind`` (does not mark them seen)."""
        with self._lock:
            return {agent: e for (k, agent), e in self._slots.items() if k is kind}

    def take_new(self, kind: MessageKind) -> dict[str, InboxEntry]:
        """Entries of ``kind`` that changed since the last ``take_new``, marking them seen."""
        with self._lock:
            fresh = {agent: self._slots[(k, agent)] for (k, agent) in self._unseen if k is kind}
            self._unseen.difference_update((kind, agent) for agent in fresh)
            return fresh

    def counts(self) -> dict[str, int]:
        """Messages dropped here, by ``<kind>_<reason>`` (a copy taken under the lock: ``put`` runs
        on other threads)."""
        with self._lock:
            return dict(self._counters)

    def discard(self, agent: str) -> None:
        """Forget every slot of ``agent`` (for a neighbour that left)."""
        with self._lock:
            for slot in [s for s in self._slots if s[1] == agent]:
                del self._slots[slot]
                self._unseen.discard(slot)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until something new arrives (True) or ``timeout_s`` passes (False).

        Read the slots *after* this returns: an arrival between the return and the read is
        then seen by the read, and wakes the next ``wait`` too.
        """
        arrived = self._event.wait(timeout_s)
        if arrived:
            self._event.clear()
        return arrived

    def bind_loop(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        """Wake ``wait_async`` on ``loop`` (default: the running loop) from ``put``."""
        loop = loop or asyncio.get_running_loop()
        event = asyncio.Event()
        with self._lock:
            self._loop, self._async_event = loop, event

    async def wait_async(self, timeout_s: float | None = None) -> bool:
        """The asyncio form of :meth:`wait`; call :meth:`bind_loop` first, on the same loop."""
        event = self._async_event
        if event is None or self._loop is not asyncio.get_running_loop():
            raise RuntimeError("bind_loop() was not called on this event loop")
        try:
            await asyncio.wait_for(event.wait(), timeout_s)
        except TimeoutError:
            return False
        event.clear()
        return True
