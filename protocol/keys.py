"""Zenoh key expressions: the one place that builds and parses covis keys.

Layout::

    covis/<swarm>/agent/<id>/vio          VioEstimate      (world server or real VIO -> agent)
    covis/<swarm>/agent/<id>/depth        DepthImage       (world server or camera -> agent)
    covis/<swarm>/agent/<id>/features     FeatureMap       (agent -> neighbours)
    covis/<swarm>/agent/<id>/trajectory   TrajectoryPlan   (agent -> neighbours)
    covis/<swarm>/agent/<id>/status       AgentStatus      (agent -> anyone)
    covis/<swarm>/alive/<id>              liveliness token of an agent
    covis/<swarm>/sim/truth               GroundTruth      (world server -> evaluators)

Swarm names and agent ids are lowercase letters, digits, ``_`` and ``-`` (1-64 characters),
so they can never inject Zenoh wildcards (``*``, ``$``) or separators (``/``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from protocol.errors import KeyExprError

ROOT = "covis"
_IDENT = re.compile(r"[a-z0-9_-]{1,64}")  # always fullmatch: "$" would accept a trailing newline

# The per-agent topics, in the order used for documentation and tests.
AGENT_TOPICS = ("vio", "depth", "features", "trajectory", "status")


def ident_ok(value: str) -> bool:
    """Whether the string ``value`` is a valid swarm name or agent id."""
    return _IDENT.fullmatch(value) is not None


def validate_ident(value: object, field: str) -> str:
    """Return ``value`` if it is a valid swarm name or agent id, else raise KeyExprError."""
    if not isinstance(value, str) or not _IDENT.fullmatch(value):
        raise KeyExprError(
            field,
            f"{value!r} is not a valid name (1-64 of lowercase letters, digits, '_' and '-')",
        )
    return value


def agent_key(swarm: str, agent: str, topic: str) -> str:
    """Key of one agent's topic, e.g. ``covis/s1/agent/a0/features``."""
    validate_ident(swarm, "swarm")
    validate_ident(agent, "agent")
    if topic not in AGENT_TOPICS:
        raise KeyExprError("topic", f"{topic!r} is not one of {', '.join(AGENT_TOPICS)}")
    return f"{ROOT}/{swarm}/agent/{agent}/{topic}"


def agent_topic_wildcard(swarm: str, topic: str) -> str:
    """Subscription key for one topic of every agent: ``covis/<swarm>/agent/*/<topic>``."""
    validate_ident(swarm, "swarm")
    if topic not in AGENT_TOPICS:
        raise KeyExprError("topic", f"{topic!r} is not one of {', '.join(AGENT_TOPICS)}")
    return f"{ROOT}/{swarm}/agent/*/{topic}"


def agent_prefix(swarm: str, agent: str) -> str:
    """Everything an agent may publish: ``covis/<swarm>/agent/<id>/**`` (for access control)."""
    validate_ident(swarm, "swarm")
    validate_ident(agent, "agent")
    return f"{ROOT}/{swarm}/agent/{agent}/**"


def alive_key(swarm: str, agent: str) -> str:
    """Liveliness token key of an agent."""
    validate_ident(swarm, "swarm")
    validate_ident(agent, "agent")
    return f"{ROOT}/{swarm}/alive/{agent}"


def alive_wildcard(swarm: str) -> str:
    """Liveliness subscription for every agent of a swarm."""
    validate_ident(swarm, "swarm")
    return f"{ROOT}/{swarm}/alive/*"


def truth_key(swarm: str) -> str:
    """Ground truth published by the world server."""
    validate_ident(swarm, "swarm")
    return f"{ROOT}/{swarm}/sim/truth"


@dataclass(frozen=True)
class ParsedKey:
    """A parsed covis key. ``agent`` and ``topic`` are ``None`` for non-agent keys."""

    swarm: str
    kind: str  # "agent", "alive" or "truth"
    agent: str | None = None
    topic: str | None = None


def parse_key(key: str) -> ParsedKey:
    """Parse any covis key; raise :class:`KeyExprError` for anything else."""
    if not isinstance(key, str):
        raise KeyExprError("key", f"expected a string, got {type(key).__name__}")
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise KeyExprError("key", f"{key!r} is not a covis key")
    swarm = validate_ident(parts[1], "key.swarm")
    if parts[2] == "agent" and len(parts) == 5:
        agent = validate_ident(parts[3], "key.agent")
        if parts[4] not in AGENT_TOPICS:
            raise KeyExprError("key.topic", f"{parts[4]!r} is not a covis topic")
        return ParsedKey(swarm, "agent", agent, parts[4])
    if parts[2] == "alive" and len(parts) == 4:
        return ParsedKey(swarm, "alive", validate_ident(parts[3], "key.agent"))
    if parts[2:] == ["sim", "truth"]:
        return ParsedKey(swarm, "truth")
    raise KeyExprError("key", f"{key!r} is not a covis key")
