"""How many candidates the next planning step samples, from how long the last steps took.

A planning step must finish within its budget (``LoopConfig.plan_budget_s``, 0.1 s): a late
step is discarded and the vehicle flies on along an older plan. How long a step takes depends
on the computer: a companion computer slower than the one the defaults were tuned on, or one
shared by several processes (eight agents and a simulator on two cores), makes every step late
at the paper's 100 candidates, and then the agent replans at a fraction of its rate. The work
of a step grows with the candidate count (sampling, scoring and most checks are per
candidate), so the count is the knob: additive increase, multiplicative decrease, as TCP
controls its window. A step longer than ``target_share`` of the budget shrinks the count by
``decrease``; a step shorter than half of that grows it by ``increase`` candidates, up to the
configured count (``PlannerConfig.sampling.n_traj``) and never below ``min_candidates``. The
band between the two keeps the count from oscillating step by step. It starts at the floor and
earns the count with short steps (``start_low``): started at the configured count, the 8 agents
of a 2-core bench swarm, which take off together, each spent their first 5-6 steps after
take-off at 300-900 ms (the decrease needs that many long steps to reach the floor) and flew
plans made from states that old while their neighbours did the same; on a computer fast enough
for the full count the ramp costs ``(n_traj - min_candidates) / increase`` steps (2 s at the
defaults) of plans chosen among fewer candidates.

The safety checks do not depend on the count: fewer candidates can only find a less rewarding
trajectory (or none, then the agent brakes as always), never an unsafe one. Pure: durations
in, counts out, no clock; the runtime measures the steps. The lockstep evaluator never uses it
(its steps take no simulated time), so evaluations keep the configured count.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.config import require


@dataclass(frozen=True)
class GovernorConfig:
    """``enabled``: adapt the count (False: always the configured count). ``target_share``: aim
    for steps of at most this share of the budget (the rest is headroom for a busy moment).
    ``decrease``: factor on the count after a long step. ``increase``: candidates added after a
    short one. ``min_candidates``: the least count. ``start_low``: the first step samples
    ``min_candidates`` (True) or the configured count (False)."""

    enabled: bool = True
    target_share: float = 0.5
    decrease: float = 0.75
    increase: int = 4
    min_candidates: int = 20
    start_low: bool = True

    def __post_init__(self) -> None:
        require(0.0 < self.target_share <= 1.0, "target_share", "must be in (0, 1]")
        require(0.0 < self.decrease < 1.0, "decrease", "must be in (0, 1)")
        require(self.increase >= 1, "increase", "must be at least 1")
        require(self.min_candidates >= 1, "min_candidates", "must be at least 1")


class CandidateGovernor:
    """The candidate count of the next step (see the module docstring)."""

    def __init__(self, max_candidates: int, config: GovernorConfig | None = None):
        require(max_candidates >= 1, "max_candidates", "must be at least 1")
        self.config = config or GovernorConfig()
        self.max_candidates = int(max_candidates)
        self.floor = min(self.config.min_candidates, self.max_candidates)
        self.count = self.floor if self.config.enabled and self.config.start_low else self.max_candidates

    def update(self, step_s: float, budget_s: float) -> int:
        """Take the duration of the step just run (s) against its budget (s); the next count."""
        cfg = self.config
        if not cfg.enabled:
            return self.count
        target = cfg.target_share * budget_s
        if step_s > target:
            self.count = max(self.floor, int(self.count * cfg.decrease))
        elif step_s < 0.5 * target:
            self.count = min(self.max_candidates, self.count + cfg.increase)
        return self.count
