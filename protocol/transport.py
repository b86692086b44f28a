"""The typed covis transport: one Zenoh session, covis messages in and out, presence.

``Transport(swarm, config)`` opens a Zenoh session (:mod:`protocol.zenoh_config`) and offers:

- ``publish(msg)``: the key follows from the message (``covis/<swarm>/agent/<msg.agent>/<kind>``,
  ground truth on ``covis/<swarm>/sim/truth``); one Zenoh publisher per key, declared on first
  use with the QoS of :mod:`protocol.qos`; a token bucket per key drops (and counts) publishes
  that come faster than the configured rate.
- ``subscribe(kind, callback, agent=None)``: every valid message of ``kind`` (from one agent,
  or every agent through a wildcard) is passed to ``callback``. Samples are decoded and
  validated first; a bad one is dropped, counted under its reason and logged once per
  reason. A message whose agent id differs from the id in its key is dropped as
  ``agent_mismatch`` (no agent may speak for another, whatever the access control does).
- ``declare_alive(agent)`` / ``watch_presence(on_join, on_leave)``: Zenoh liveliness tokens.
- ``stats()`` / ``counters()``: what was published, rate limited, received and dropped.

Threading. Zenoh hands each subscription's samples to a bounded ring buffer
(``TransportConfig.subscriber_queue``) that drops the oldest when full, so Zenoh's own
threads never wait for Python. One covis worker thread per subscription drains the ring,
decodes, validates and calls the callback; the callback must not block (hand the message to
the owner's loop, e.g. with :class:`protocol.inbox.LatestInbox`). An exception in the
callback is caught, counted and logged once; it never reaches Zenoh or stops the worker.
Presence callbacks run on the watch's own worker thread, under the same rules. All
worker threads are daemons, and ``close()`` (or the ``with`` block) ends them.
"""

from __future__ import annotations

import atexit
import enum
import json
import logging
import threading
import time
import weakref
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import zenoh

from protocol.codec import decode, encoder_of
from protocol.errors import ConfigError, LimitError, ProtocolError
from protocol.keys import (
    ParsedKey,
    agent_key,
    agent_topic_wildcard,
    alive_key,
    alive_wildcard,
    parse_key,
    truth_key,
    validate_ident,
)
from protocol.messages import Message, MessageKind
from protocol.qos import KIND_QOS, ZENOH_CONGESTION, TokenBucket, bucket_for
from protocol.subscription import PresenceWatch, Subscription  # re-exported: part of the transport API
from protocol.zenoh_config import TransportConfig, build_zenoh_config, check_tls_files

log = logging.getLogger("covis.transport")

MAX_REASONS_PER_KIND = 32  # distinct drop reasons kept per kind; hostile input cannot grow the table
MAX_CACHED_KEYS = 4096  # parsed keys and built keys kept per transport (bounded against hostile keys)

# Transports not yet closed. At interpreter exit they are closed before Python finalizes:
# a worker thread still waiting inside Zenoh when the interpreter tears down daemon threads
# would abort the process ("FATAL: exception not rethrown") instead of exiting cleanly.
_OPEN: weakref.WeakSet[Transport] = weakref.WeakSet()


@atexit.register
def _close_open_transports() -> None:
    for transport in list(_OPEN):
        try:
            transport.close()
        except Exception:  # exiting anyway; one broken session must not keep the others open
            log.exception("closing a transport at exit failed")


_ROLE_NAMES = ("router", "world", "observer")  # protocol.certs.ROLES: members that are not agents


def _certificate_name(cfg: TransportConfig) -> str | None:
    if not cfg.tls:
        return None
    from protocol.certs import common_name  # cryptography is imported only where TLS is used

    try:
        with open(cfg.tls_cert, "rb") as fh:
            return common_name(fh.read())
    except (ValueError, IndexError) as err:  # not a PEM certificate, or one without a common name
        raise ConfigError("transport.tls_cert", f"{cfg.tls_cert}: not a certificate with a common name "
                          f"({type(err).__name__})") from None


def _first_line(err: Exception) -> str:
    """Zenoh's message without the Rust source locations it appends ("... at file.rs:61.")."""
    text = str(err).splitlines()[0] if str(err) else type(err).__name__
    return text.split(" at /")[0].rstrip(".:[ ") or text


class PublishOutcome(enum.Enum):
    """What :meth:`Transport.publish` did with a message."""

    SENT = "sent"  # handed to Zenoh (which may still drop it on a full link: congestion DROP)
    RATE_LIMITED = "rate_limited"  # faster than the key's rate limit: dropped and counted
    FAILED = "failed"  # Zenoh refused it (e.g. the session is closing): counted and logged once


class Transport:
    """A covis swarm member's Zenoh session (see the module docstring)."""

    def __init__(self, swarm: str, config: TransportConfig | None = None, *,
                 clock: Callable[[], int] = time.monotonic_ns):
        self.swarm = validate_ident(swarm, "swarm")
        self.config = config or TransportConfig()
        self._clock = clock
        self._lock = threading.Lock()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._buckets: dict[str, TokenBucket] = {}
        self._subscriptions: list[Subscription] = []
        self._tokens: list[zenoh.LivelinessToken] = []
        self._counts: dict[str, defaultdict[str, int]] = {
            name: defaultdict(int) for name in ("published", "rate_limited", "publish_failed", "received",
                                                 "callback_errors", "foreign_publish")}
        self._dropped: defaultdict[str, defaultdict[str, int]] = defaultdict(lambda: defaultdict(int))
        self._logged: set[tuple[str, str]] = set()
        # Keys repeat (one per agent and topic): parse and build each once, not per sample.
        self._parsed_keys: dict[str, ParsedKey] = {}
        self._built_keys: dict[tuple[MessageKind, str], str] = {}
        self._routes: dict[tuple[type[Message], str], tuple[str, str, TokenBucket | None, zenoh.Publisher, bool,
                                                             Callable]] = {}
        self._published = self._counts["published"]
        self._closed = False
        check_tls_files(self.config)
        self._tls_identity = _certificate_name(self.config)
        try:
            self.session = zenoh.open(build_zenoh_config(self.config))
            """The underlying Zenoh session, for tools that need raw Zenoh (covis code uses this class)."""
        except zenoh.ZError as err:  # e.g. a listen endpoint that is taken or not on this host
            raise ConfigError("transport.listen", f"cannot open the Zenoh session: {_first_line(err)}") from None
        _OPEN.add(self)

    # --- lifecycle -------------------------------------------------------------------------

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare everything, stop the worker threads and close the session. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            _OPEN.discard(self)
            subscriptions, self._subscriptions = self._subscriptions, []
            publishers, self._publishers = list(self._publishers.values()), {}
            self._routes = {}
            tokens, self._tokens = self._tokens, []
        for sub in subscriptions:
            sub.close()
        for entity in (*publishers, *tokens):
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass
        self.session.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def zid(self) -> str:
        return str(self.session.zid())

    @property
    def tls_identity(self) -> str | None:
        """The common name of this node's TLS certificate (who the access control sees), or None."""
        return self._tls_identity

    def locators(self, timeout_s: float = 5.0) -> list[str]:
        """The endpoints this session actually listens on (needs ``admin_space``; else [])."""
        if not self.config.admin_space:
            return []
        role = "router" if self.config.mode.value == "router" else "peer"
        key = f"@/{self.zid}/{role}"
        try:
            for reply in self.session.get(key, timeout=timeout_s):
                if reply.ok is not None:
                    return list(json.loads(reply.ok.payload.to_string()).get("locators", []))
        except (zenoh.ZError, ValueError):
            pass
        return []

    # --- publishing ------------------------------------------------------------------------

    def key_of(self, msg: Message) -> str:
        """The key ``msg`` is published on."""
        agent = getattr(msg, "agent", "")
        key = self._built_keys.get((msg.KIND, agent))
        if key is None:
            key = truth_key(self.swarm) if msg.KIND is MessageKind.TRUTH else \
                agent_key(self.swarm, agent, msg.KIND.value)
            if len(self._built_keys) >= MAX_CACHED_KEYS:
                self._built_keys.clear()
            self._built_keys[(msg.KIND, agent)] = key
        return key

    def publish(self, msg: Message) -> PublishOutcome:
        """Encode and publish ``msg``; never blocks on receivers (congestion control DROP).

        In a secure swarm an agent's certificate names the one agent it may publish for; a
        message for another agent is still handed to Zenoh (the router's access control refuses
        it), and the first one is logged, since it usually means a wrong ``--id`` or certificate.
        """
        # What a key needs (publisher, rate limiter, counter label) is looked up once per
        # (class, agent), not rebuilt per message: a publisher runs after an idle gap with cold
        # caches, where each Python operation costs several times its hot-loop time.
        route = self._routes.get((type(msg), getattr(msg, "agent", "")))
        if route is None:
            route = self._route(msg)
        key, kind, bucket, publisher, foreign, encoder = route
        if foreign:
            self._count_once("foreign_publish", kind, f"publishing as {msg.agent!r} with the certificate of "
                             f"{self._tls_identity!r}: the swarm's access control refuses it "
                             "(wrong --id or certificate?)")
        if self._closed:
            raise RuntimeError("publish() on a closed Transport")
        if bucket is not None:
            with self._lock:
                allowed = bucket.allow(self._clock())
                if not allowed:
                    self._counts["rate_limited"][kind] += 1
            if not allowed:
                return PublishOutcome.RATE_LIMITED
        payload = encoder(msg)  # protocol.codec.encode without its dispatch on the class
        try:
            publisher.put(payload)
        except zenoh.ZError as err:  # e.g. the session is closing; a flying agent carries on
            self._count_once("publish_failed", kind, f"publish on {key} failed: {err}")
            return PublishOutcome.FAILED
        with self._lock:
            self._published[kind] += 1
        return PublishOutcome.SENT

    def _route(self, msg: Message) -> tuple[str, str, TokenBucket | None, zenoh.Publisher, bool, Callable]:
        """(key, kind label, rate limiter or None if unlimited, publisher, foreign, encoder) of ``msg``'s key."""
        key, kind = self.key_of(msg), msg.KIND
        identity = self._tls_identity
        foreign = identity is not None and identity not in _ROLE_NAMES and getattr(msg, "agent", identity) != identity
        with self._lock:
            if self._closed:
                raise RuntimeError("publish() on a closed Transport")
            bucket = self._buckets.get(key)
            if bucket is None:
                bucket = self._buckets[key] = bucket_for(kind, self.config.rate_limits)
            publisher = self._publishers.get(key) or self._declare_publisher(key, kind)
            route = (key, kind.value, bucket if bucket.rate_hz > 0 else None, publisher, foreign, encoder_of(msg))
            if len(self._routes) >= MAX_CACHED_KEYS:
                self._routes.clear()
            self._routes[(type(msg), getattr(msg, "agent", ""))] = route
        return route

    def _declare_publisher(self, key: str, kind: MessageKind) -> zenoh.Publisher:
        qos = KIND_QOS[kind]
        publisher = self.session.declare_publisher(
            key, congestion_control=ZENOH_CONGESTION[self.config.congestion], priority=qos.priority,
            express=qos.express, reliability=qos.reliability)
        self._publishers[key] = publisher
        return publisher

    # --- subscribing -----------------------------------------------------------------------

    def subscribe(self, kind: MessageKind, callback: Callable[[Message], Any], *,
                  agent: str | None = None) -> Subscription:
        """Call ``callback(msg)`` for every valid ``kind`` message (of ``agent``, or of all).

        Returns a :class:`Subscription`; closing the transport closes it too.
        """
        kind = MessageKind(kind)
        if kind is MessageKind.TRUTH:
            if agent is not None:
                raise ValueError("ground truth has no sending agent; subscribe with agent=None")
            key = truth_key(self.swarm)
        elif agent is None:
            key = agent_topic_wildcard(self.swarm, kind.value)
        else:
            key = agent_key(self.swarm, agent, kind.value)
        with self._lock:
            if self._closed:
                raise RuntimeError("subscribe() on a closed Transport")
            zsub = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(self.config.subscriber_queue))
            sub = Subscription(key, kind.value, zsub, self._sample_handler(kind, callback))
            self._subscriptions.append(sub)
        sub.start()
        return sub

    def _sample_handler(self, kind: MessageKind, callback: Callable[[Message], Any]) -> Callable[[zenoh.Sample], None]:
        """The function the subscription's worker calls per sample: validate, count, deliver.

        Everything that is the same for every sample of the subscription is bound here once, so
        that a sample costs only its own checks: it runs after an idle gap with cold caches,
        where each Python operation costs several times its hot-loop time.
        """
        label, swarm, limits = kind.value, self.swarm, self.config.decode_limits
        max_bytes, check_agent, put = limits.max_bytes, kind is not MessageKind.TRUTH, zenoh.SampleKind.PUT
        parsed_keys, received, lock = self._parsed_keys, self._counts["received"], self._lock

        # One function, no helper call: each Python frame and each call into Zenoh's bindings
        # costs microseconds after an idle gap. A DELETE sample has no payload, so it can never
        # decode: its kind is looked at only once decoding has failed.
        def handle(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                parsed = parsed_keys.get(key) or self._parse_key(key)
                payload = sample.payload
                size = len(payload)
                if size > max_bytes:  # refuse before copying
                    raise LimitError("payload", f"{size} bytes exceed the limit of {max_bytes}")
                msg = decode(payload.to_bytes(), limits)
            except ProtocolError as err:
                if sample.kind != put:
                    return self._drop(label, "delete", "a DELETE sample on a covis data key")
                return self._drop(label, err.reason, f"on {key}: {err}")
            if msg.KIND is not kind:
                return self._drop(label, "kind_mismatch", f"a {msg.KIND.value} message on {key}")
            if parsed.swarm != swarm:  # cannot happen through our own key expressions
                return self._drop(label, "swarm_mismatch", f"swarm {parsed.swarm!r} on {key}")
            if check_agent and msg.agent != parsed.agent:
                return self._drop(label, "agent_mismatch", f"agent {msg.agent!r} published on {key}")
            with lock:
                received[label] += 1
            try:
                callback(msg)
            except Exception:  # a subscriber's bug must not kill the worker or reach Zenoh
                self._count_once("callback_errors", label, f"callback for {label} raised", exc_info=True)

        return handle

    def _parse_key(self, key: str) -> ParsedKey:
        parsed = parse_key(key)  # raises KeyExprError: nothing invalid is cached
        with self._lock:
            if len(self._parsed_keys) >= MAX_CACHED_KEYS:
                self._parsed_keys.clear()
            self._parsed_keys[key] = parsed
        return parsed

    def _drop(self, label: str, reason: str, detail: str) -> None:
        """Count a dropped sample under ``label`` (a kind, or "presence") and its reason; log the first."""
        with self._lock:
            reasons = self._dropped[label]
            if reason not in reasons and len(reasons) >= MAX_REASONS_PER_KIND:
                reason = "other"
            reasons[reason] += 1
            first = (label, reason) not in self._logged
            self._logged.add((label, reason))
        if first:
            log.warning("dropped a %s sample (%s) %s; further drops for this reason are only counted",
                        label, reason, detail)

    def _count_once(self, table: str, kind: str, text: str, *, exc_info: bool = False) -> None:
        with self._lock:
            self._counts[table][kind] += 1
            first = (table, kind) not in self._logged
            self._logged.add((table, kind))
        if first:
            log.error("%s; further occurrences are only counted", text, exc_info=exc_info)

    # --- presence --------------------------------------------------------------------------

    def declare_alive(self, agent: str) -> zenoh.LivelinessToken:
        """Announce ``agent`` on ``covis/<swarm>/alive/<agent>`` until closed or the process dies."""
        token = self.session.liveliness().declare_token(alive_key(self.swarm, agent))
        with self._lock:
            self._tokens.append(token)
        return token

    def watch_presence(self, on_join: Callable[[str], Any], on_leave: Callable[[str], Any]) -> PresenceWatch:
        """Call ``on_join(agent)`` / ``on_leave(agent)`` as agents appear and disappear.

        Agents already present are reported as joins right away (liveliness history). A joined
        agent is reported to leave once: when it closes its transport, or when Zenoh loses its
        session (link closed, or no keep-alive within ``lease_ms``). This session's own tokens
        are reported too.
        """
        watch = PresenceWatch(self, on_join, on_leave)
        key = alive_wildcard(self.swarm)
        with self._lock:
            if self._closed:
                raise RuntimeError("watch_presence() on a closed Transport")
            # A FIFO, not a ring: a join or leave must never be overwritten. Presence changes
            # are rare and the worker only updates a set, so the channel never fills.
            zsub = self.session.liveliness().declare_subscriber(key, zenoh.handlers.FifoChannel(1024), history=True)
            watch.attach(Subscription(key, "presence", zsub, watch.on_sample))
            self._subscriptions.append(watch)
        watch.start()
        return watch

    # --- statistics ------------------------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        """Plain-dict counters: ``published``, ``rate_limited``, ``publish_failed``,
        ``received``, ``callback_errors`` and ``foreign_publish`` (messages for another agent
        than the certificate's) by kind, ``dropped`` by kind and reason."""
        with self._lock:
            out: dict[str, Any] = {name: dict(table) for name, table in self._counts.items()}
            out["dropped"] = {kind: dict(reasons) for kind, reasons in self._dropped.items()}
        return out

    def counters(self) -> dict[str, int]:
        """The same counters flattened for :class:`~protocol.messages.AgentStatus`:
        ``tx.features``, ``rx.trajectory``, ``drop.features.agent_mismatch``..."""
        s = self.stats()
        names = {"published": "tx", "rate_limited": "rate_limited", "publish_failed": "tx_failed",
                 "received": "rx", "callback_errors": "callback_errors", "foreign_publish": "tx_foreign"}
        flat = {f"{short}.{kind}": n for table, short in names.items() for kind, n in s[table].items()}
        for kind, reasons in s["dropped"].items():
            flat.update({f"drop.{kind}.{reason}"[:128]: n for reason, n in reasons.items()})
        return flat
