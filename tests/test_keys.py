"""Key expressions build, parse and reject unsafe names."""

from __future__ import annotations

import pytest

from protocol import keys
from protocol.errors import KeyExprError


def test_build_and_parse_round_trip():
    for topic in keys.AGENT_TOPICS:
        k = keys.agent_key("swarm-1", "a_0", topic)
        assert k == f"covis/swarm-1/agent/a_0/{topic}"
        assert keys.parse_key(k) == keys.ParsedKey("swarm-1", "agent", "a_0", topic)
    assert keys.parse_key(keys.alive_key("s", "a1")) == keys.ParsedKey("s", "alive", "a1")
    assert keys.parse_key(keys.truth_key("s")) == keys.ParsedKey("s", "truth")
    assert keys.agent_topic_wildcard("s", "features") == "covis/s/agent/*/features"
    assert keys.agent_prefix("s", "a1") == "covis/s/agent/a1/**"
    assert keys.alive_wildcard("s") == "covis/s/alive/*"


@pytest.mark.parametrize("bad", ["", "A", "a/b", "a*", "$x", "a?", "a#", "a b", "x" * 65, None, 3, "a0\n", "\na0"])
def test_bad_names_are_rejected(bad):
    with pytest.raises(KeyExprError):
        keys.agent_key("s", bad, "vio")
    with pytest.raises(KeyExprError):
        keys.truth_key(bad)


@pytest.mark.parametrize(
    "key", ["covis/s/agent/a/bogus", "covis/s/agent/a", "other/s/agent/a/vio", "covis/S/alive/a", "covis/s/sim/x", 5]
)
def test_parse_rejects_foreign_keys(key):
    with pytest.raises(KeyExprError):
        keys.parse_key(key)
