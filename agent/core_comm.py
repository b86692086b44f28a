"""The communication step of :class:`agent.core.AgentCore` (10 Hz): align the own map with the
live neighbours' latest maps (:func:`agent.alignment.align`), apply the result to the persistent
correction, carry the flown plan into the corrected frame, and build the map to share."""

from __future__ import annotations

from typing import Any

import numpy as np

from agent.agent_config import VehicleFrame
from agent.alignment import align
from agent.alignment_types import AgentMapInput, AlignmentStatus
from agent.core_types import CommOutcome
from agent.geometry import invert_transform, transform_points, yaw_of
from protocol.messages import FeatureMap, HealthFlags


class CommunicationStep:
    """Mixin of :class:`agent.core.AgentCore` (its state; see there): the communication step."""

    def _own_map_input(self) -> AgentMapInput | None:
        vio = self._own.vio
        if vio is None:
            return None
        T_W_B, cov = self.correction.pose_in_world(vio.T_V_B, vio.pose_cov, vio.stamp_ns)
        return AgentMapInput(self.id, T_W_B, cov, vio.descriptors, vio.points_B, vio.point_cov_B,
                             vio.landmark_ids, vio.seq, vio.stamp_ns)

    def communicate(self, now_ns: int, *, run_alignment: bool = True) -> CommOutcome:
        """Align with the live neighbours' latest maps (unless ``run_alignment`` is False: the runtime
        paces alignments by their cost), update the correction, and share our map."""
        b = self.config.behaviour
        dropped = self.neighbours.prune(now_ns)
        own = self._own_map_input()
        record: dict[str, Any] = {"t_ns": now_ns, "dropped_neighbours": dropped}
        if own is None:
            return CommOutcome(None, None, {**record, "skipped": "no_vio"})
        result = None
        maps = self.neighbours.live_maps(now_ns) if b.share_maps else []
        if maps and not run_alignment:
            record.update(neighbours=[m.agent for m in maps], status="not_this_step")
        elif maps:
            inputs = [own] + [AgentMapInput.from_feature_map(m) for m in maps]
            result = align(inputs, self.config.alignment)
            vio = self._own.vio
            with self._frame_lock:
                T_W_V_before = self.correction.T_W_V
                applied = self.correction.apply(result, self.id, vio_cov=vio.pose_cov, stamp_ns=vio.stamp_ns)
                if applied:
                    record["plan_moved_m"] = self._carry_plan(T_W_V_before, now_ns)
            self._last_alignment = result
            self._map_W = np.ascontiguousarray(result.union.points_W)
            mine = result.agent(self.id)
            aligned = mine.status is AlignmentStatus.ALIGNED
            self._set_health(HealthFlags.ALIGNED, aligned)
            self.counters["alignments"] += 1
            self.counters["alignments_applied"] += int(applied)
            record.update(
                neighbours=[m.agent for m in maps], status=mine.status.value, applied=applied,
                xi=mine.xi, n_union=len(result.union), n_fused=result.n_fused,
                edges=[{"agents": e.agents, "status": e.status.value, "inliers": e.n_inliers} for e in result.edges],
                iterations=result.solver.iterations, error=result.error,
            )
        else:
            self._set_health(HealthFlags.ALIGNED, False)
            self._map_W = transform_points(own.T_W_B, own.points_B) if len(own.points_B) else np.zeros((0, 3))
            record.update(neighbours=[], status="alone", n_union=int(self._map_W.shape[0]))
        T_W_V = self.correction.T_W_V
        record["T_W_V_translation_m"] = T_W_V[:3, 3]
        record["T_W_V_yaw_rad"] = float(yaw_of(T_W_V[:3, :3]))
        return CommOutcome(self._feature_map_message(), result, record)

    def _carry_plan(self, T_W_V_before: np.ndarray, now_ns: int) -> float:
        """Carry the flown plan into the corrected W; returns how far its current reference moved in W (m).

        Where the autopilot controls in V (:class:`VehicleFrame.VIO`), a setpoint ``p_W`` goes out
        as ``T_V_W @ p_W``: left in W, the plan would turn a correction into motion of the vehicle,
        a step of the setpoint that no check has passed (decimetres when an alignment first
        succeeds after a long gap), towards whatever the plan was never checked against. Carried,
        the plan keeps its place in V, where the depth images and both memories have it, and
        the next planning step (which starts from it) goes towards the goal's corrected place
        through every check. With a FIXED frame a correction moves no setpoint, so nothing moves.
        """
        if self.active is None or self.config.vehicle_frame is not VehicleFrame.VIO:
            return 0.0
        T_new_old = self.correction.T_W_V @ invert_transform(T_W_V_before)
        before = self.active.reference(now_ns)[0]
        self.active = self.active.moved(T_new_old, self._next_seq("plan"))
        self.counters["plan_carried"] += 1
        return float(np.linalg.norm(self.active.reference(now_ns)[0] - before))

    def _feature_map_message(self) -> FeatureMap:
        vio = self._own.vio
        T_W_B, cov = self.correction.pose_in_world(vio.T_V_B, vio.pose_cov, vio.stamp_ns)
        keep = slice(None)
        m = vio.descriptors.shape[0]
        cap = self.config.behaviour.max_shared_features
        if m > cap:  # keep the nearest features: the best-measured and most likely shared
            keep = np.sort(np.argsort(np.linalg.norm(vio.points_B, axis=1), kind="stable")[:cap])
        ids = None if vio.landmark_ids is None else vio.landmark_ids[keep]
        return FeatureMap(agent=self.id, seq=self._next_seq("features"), stamp_ns=vio.stamp_ns, T_W_B=T_W_B,
                          pose_cov=cov, descriptors=vio.descriptors[keep], points_B=vio.points_B[keep],
                          point_cov_B=vio.point_cov_B[keep], landmark_ids=ids)
