"""What an agent knows about its neighbours: their latest maps and plans, and whether they live.

Ordering. Each sender stamps its messages on its own clock; a message older than the newest
one accepted from the same sender and kind (by ``Message.order_key``: stamp, then seq) is out
of order and dropped. (In an agent process the inbox already drops most of these, by the same
key, so that they cannot displace newer ones before the loops read them: protocol.inbox.)
A repeat of the newest (same stamp and seq) is a duplicate: it proves the sender is alive but
changes nothing. Ordering is by stamp first so that a neighbour that restarted (its ``seq``
starts again at 0, its clock does not go back) is accepted at once.

Age. Clocks are synchronised across the swarm (see :mod:`agent.runtime`), so a message's own
stamp tells how old it is. A map stamped more than ``timeout_s`` before the receiver's sensor
clock (its own latest VIO stamp, or ``now`` if that is earlier: a simulator that cannot keep
real time stamps every agent's frames late alike), or a trajectory that ended more than
``timeout_s`` ago, is stale: dropped, counted, and it does not count as hearing from the sender
(a replay of captured traffic cannot keep a dead neighbour alive, nor bring back one that
left). A message stamped more than ``max_clock_skew_s`` in the future is dropped too: accepted,
it would make every genuine message of that sender look out of order until the clock caught
up.

Liveness. A neighbour is live while its liveliness token exists (when presence is known) and
it was heard from within ``timeout_s`` (local arrival time): a process that hangs keeps its
token but stops talking. A neighbour that leaves is forgotten entirely, so one that comes back
starts clean. Trajectories whose end lies more than ``timeout_s`` in the past are stale.

Departed vehicles. A neighbour whose process leaves or falls silent still has a vehicle: its
autopilot holds or lands where our link to it ended. Forgetting its trajectory with its map
let another agent fly through that vehicle (the fault test's killed agent, closest 0.35 m). So
the table keeps, for ``departed_hold_s`` (``BehaviourConfig``, 30 s) or until the neighbour sends a
plan again, a hold at
the position its last plan had when it left (:meth:`departed_plans`): for the inter-agent
check only, never for alignment or covisibility.

Live vehicles whose plan is stale. A neighbour that is still talking (its maps arrive) can go
on sending a plan that ended long ago: an overloaded agent's late steps are discarded, its
previous trajectory continues past its end (its vehicle holds the end state), and that is the
plan it publishes. Leaving that vehicle out of the inter-agent check, as a stale plan was,
made it invisible. In an 8-agent soak on 2 cores (600 s, 91-94 % of planning slots missed) a
planning step saw 5.4-5.7 of its 7 live neighbours on average (all 7 in 15-29 % of the steps),
and two vehicles whose VIO was fine came within 0.25 m (0.13 m by their own corrected
estimates; 224 frames with a pair below ``d_safe`` 0.6 m). So such a neighbour is held where
its plan ended (:meth:`stale_holds`), for the inter-agent check only, like a departed one. The
same soak with the holds: all 7 in every step, closest approach 0.67 m, no frame below
``d_safe`` (one run each).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from protocol.messages import FeatureMap, TrajectoryPlan


@dataclass
class NeighbourState:
    agent: str
    feature_map: FeatureMap | None = None
    map_key: tuple[int, int] = (-1, -1)
    plan: TrajectoryPlan | None = None
    plan_key: tuple[int, int] = (-1, -1)
    last_heard_ns: int = 0
    present: bool | None = None  # liveliness: None until the presence watch reports


class NeighbourTable:
    """Latest map and plan per neighbour, with ordering, duplicates and liveness (see module doc)."""

    def __init__(self, own_id: str, timeout_s: float, max_clock_skew_s: float = 0.5, departed_hold_s: float = 30.0):
        self.own_id = own_id
        self.timeout_ns = int(timeout_s * 1e9)
        self.departed_hold_ns = int(departed_hold_s * 1e9)
        self.max_skew_ns = int(max_clock_skew_s * 1e9)
        self._table: dict[str, NeighbourState] = {}
        self._departed: dict[str, TrajectoryPlan] = {}  # holds where departed vehicles were left
        self.counters: Counter[str] = Counter()

    def _state(self, agent: str) -> NeighbourState:
        st = self._table.get(agent)
        if st is None:
            st = self._table[agent] = NeighbourState(agent)
        return st

    def _admit(self, agent: str, old_key: tuple[int, int], key: tuple[int, int], kind: str, now_ns: int,
               fresh_until_ns: int) -> bool:
        """``key``: (stamp, seq) ordering key; ``fresh_until_ns``: when the message goes stale."""
        if agent == self.own_id:
            self.counters[f"{kind}_own_echo"] += 1
            return False
        if key[0] > now_ns + self.max_skew_ns:
            self.counters[f"{kind}_future"] += 1
            return False
        if now_ns - fresh_until_ns > self.timeout_ns:
            self.counters[f"{kind}_stale"] += 1
            return False
        st = self._state(agent)
        st.last_heard_ns = max(st.last_heard_ns, now_ns)
        if key == old_key:
            self.counters[f"{kind}_duplicate"] += 1
            return False
        if key < old_key:
            self.counters[f"{kind}_out_of_order"] += 1
            return False
        self.counters[f"{kind}_accepted"] += 1
        return True

    def ingest_map(self, msg: FeatureMap, now_ns: int, sensor_clock_ns: int | None = None) -> bool:
        """Store a neighbour's map; False if it was dropped (own, future, stale, duplicate, out of order).

        ``sensor_clock_ns``: the receiver's own latest sensor stamp, against which the map's age is
        judged when it is earlier than ``now_ns`` (see the module docstring)."""
        old = self._table[msg.agent].map_key if msg.agent in self._table else (-1, -1)
        key = msg.order_key
        lag_ns = 0 if sensor_clock_ns is None else max(0, now_ns - sensor_clock_ns)
        if not self._admit(msg.agent, old, key, "map", now_ns, msg.stamp_ns + lag_ns):
            return False
        st = self._table[msg.agent]
        st.feature_map, st.map_key = msg, key
        return True

    def ingest_plan(self, msg: TrajectoryPlan, now_ns: int) -> bool:
        """Store a neighbour's trajectory; False if it was dropped."""
        old = self._table[msg.agent].plan_key if msg.agent in self._table else (-1, -1)
        key = msg.order_key
        if not self._admit(msg.agent, old, key, "plan", now_ns, _end_ns(msg)):
            return False
        st = self._table[msg.agent]
        st.plan, st.plan_key = msg, key
        self._departed.pop(msg.agent, None)  # back: its own plan says where it is
        return True

    def joined(self, agent: str) -> None:
        if agent != self.own_id:
            self._state(agent).present = True

    def left(self, agent: str, now_ns: int | None = None) -> None:
        """A neighbour's liveliness token went away: forget everything about it but where its
        vehicle was left (``now_ns``: when; None keeps no hold)."""
        st = self._table.pop(agent, None)
        if st is not None:
            self.counters["left"] += 1
            self._depart(st, now_ns)

    def prune(self, now_ns: int) -> list[str]:
        """Forget neighbours not heard from within the timeout; returns who was dropped."""
        gone = [a for a, st in self._table.items() if now_ns - st.last_heard_ns > self.timeout_ns]
        for a in gone:
            self._depart(self._table.pop(a), now_ns)
            self.counters["timed_out"] += 1
        return gone

    def _depart(self, st: NeighbourState, now_ns: int | None) -> None:
        if st.plan is None or now_ns is None:
            return
        self._departed[st.agent] = _hold(st.plan, now_ns)

    def departed_plans(self, now_ns: int) -> list[TrajectoryPlan]:
        """Holds where departed neighbours' vehicles were left, for ``departed_hold_s``."""
        for a in [a for a, p in self._departed.items() if now_ns - p.t_start_ns > self.departed_hold_ns]:
            del self._departed[a]
        return [p for a, p in sorted(self._departed.items()) if a not in self._table or self._table[a].plan is None]

    def stale_holds(self, now_ns: int) -> list[TrajectoryPlan]:
        """Holds where live neighbours' plans ended, for those that ended more than the timeout
        ago (see the module docstring), in id order; each starts at its plan's end."""
        return [_hold(st.plan, _end_ns(st.plan)) for st in self.live(now_ns)
                if st.plan is not None and self._ended_long_ago(st.plan, now_ns)]

    def _ended_long_ago(self, p: TrajectoryPlan, now_ns: int) -> bool:
        """The plan ended more than the timeout before ``now_ns``: stale."""
        return now_ns - _end_ns(p) > self.timeout_ns

    def live(self, now_ns: int) -> list[NeighbourState]:
        """Neighbours heard within the timeout and not known to be absent, in id order."""
        return [
            st for a, st in sorted(self._table.items())
            if st.present is not False and now_ns - st.last_heard_ns <= self.timeout_ns
        ]

    def live_maps(self, now_ns: int) -> list[FeatureMap]:
        return [st.feature_map for st in self.live(now_ns) if st.feature_map is not None]

    def live_plans(self, now_ns: int, *, count: bool = True) -> list[TrajectoryPlan]:
        """Live neighbours' plans, minus those that ended more than the timeout ago (counted as
        ``plan_stale`` unless ``count`` is false: a second look within the same step)."""
        out = []
        for st in self.live(now_ns):
            p = st.plan
            if p is None:
                continue
            if self._ended_long_ago(p, now_ns):
                self.counters["plan_stale"] += int(count)
                continue
            out.append(p)
        return out

    def __len__(self) -> int:
        return len(self._table)

    def ids(self) -> list[str]:
        return sorted(self._table)


def _end_ns(p: TrajectoryPlan) -> int:
    """When the plan's trajectory ends (ns, the sender's clock)."""
    return p.t_start_ns + int(p.duration_s * 1e9)


def _hold(p: TrajectoryPlan, t_ns: int) -> TrajectoryPlan:
    """A stationary plan from ``t_ns`` at the position ``p`` has then (held at its end after it)."""
    from agent.primitives import MinJerkTrajectory  # (the table itself is message-level)

    where = MinJerkTrajectory.from_plan_message(p).position_clamped(np.array([(t_ns - p.t_start_ns) * 1e-9]))
    zero = np.zeros(3)
    return TrajectoryPlan(agent=p.agent, seq=p.seq, t_start_ns=t_ns, duration_s=1e-3, p0=where.reshape(3), v0=zero,
                          a0=zero, alpha=zero, beta=zero, gamma=zero, yaw_policy=p.yaw_policy, yaw_rad=p.yaw_rad,
                          tracking_peak_m=p.tracking_peak_m)
