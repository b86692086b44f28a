"""The world server's ground-truth record: what really happened, for summaries and plots.

``<dir>/sim.jsonl`` (see :mod:`agent.run_record`) holds a ``world`` line (name, agents, starts,
goals, initial VIO frames), one ``frame`` line per camera frame (true and estimated positions,
visible and pairwise covisible landmark counts, VIO health, collisions, the closest pair) and,
at the end, a ``landmarks`` line: every landmark's position, which agents ever saw it
(``seen_by`` bitmask, bit i = agent i) and whether two or more saw it in the same frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agent.run_record import RunRecord


class TruthRecorder:
    """Writes the ground truth of a :class:`sim_world.world.World` frame by frame."""

    def __init__(self, world, record_dir: str | Path):
        self.world = world
        self.record = RunRecord(Path(record_dir) / "sim.jsonl")
        n_landmarks = world.env.landmarks.positions_W.shape[0]
        self._seen = np.zeros((world.n, n_landmarks), dtype=bool)
        self._coseen = np.zeros(n_landmarks, dtype=bool)
        self.record.write("world", name=world.env.name, agents=list(world.agents), starts=world.starts,
                          goals=world.goals, T_W_V=[world.initial_T_W_V(i) for i in range(world.n)])

    def on_frame(self, frame) -> None:
        t = frame.truth
        vis = t.visible
        self._seen |= vis
        both = vis.sum(axis=0) >= 2
        self._coseen |= both
        n = vis.shape[0]
        iu = np.triu_indices(n, 1)
        covis = (vis[:, None, :] & vis[None, :, :]).sum(axis=2)[iu] if n > 1 else np.zeros(0, int)
        self.record.write(
            "frame", t_s=round(t.t_ns * 1e-9, 4), stamp_ns=frame.stamp_ns,
            p_true=np.round(t.T_W_B[:, :3, 3], 4), p_est=np.round(t.T_W_B_est[:, :3, 3], 4),
            visible=vis.sum(axis=1), covisible=covis, health=[h.value for h in t.health],
            collided=t.collided, min_separation_m=t.min_separation_m,
        )

    def close(self) -> None:
        bits = (self._seen.astype(np.int64) << np.arange(self._seen.shape[0])[:, None]).sum(axis=0)
        self.record.write("landmarks", positions_W=np.round(self.world.env.landmarks.positions_W, 3),
                          seen_by=bits, coseen=self._coseen)
        self.record.close()
