"""The planner's objective: ``k_goal R_goal + k_perc_eff R_perc`` of trajectories
(:func:`score_trajectories`), the perception weight's taper near the goal, the neighbours'
camera views for covisibility, and the progress floor (:func:`progress_eligible`)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from agent.attitude import camera_poses, sample_poses
from agent.planner_config import PlannerConfig
from agent.planner_types import PlannerInputs, TrajectoryScores
from agent.primitives import MinJerkTrajectory
from agent.rewards import CameraViews, NeighbourViews, goal_reward, perception_scores, pose_times
from protocol.messages import YawPolicy


def _neighbour_views(inputs: PlannerInputs, config: PlannerConfig, t: np.ndarray) -> list[NeighbourViews]:
    """Each neighbour's camera poses at the candidates' pose times ``t (n, k)`` (held after its end).

    Neighbours that share a yaw policy and a camera mount are evaluated as one batch (one
    trajectory per neighbour, each at its own times ``t - start_rel_s``): with seven
    neighbours, one call per neighbour cost a fifth of a planning step. Every operation is
    per element, so the poses are those of one call per neighbour.
    """
    nbs = [nb for nb in inputs.neighbours if nb.sees]
    cams = [nb.camera or config.camera for nb in nbs]
    groups: dict[tuple, list[int]] = {}
    for q, (nb, cam) in enumerate(zip(nbs, cams, strict=True)):
        groups.setdefault((nb.yaw_policy, cam.T_B_C.tobytes()), []).append(q)
    T_W_C: list[np.ndarray | None] = [None] * len(nbs)
    flat = t.reshape(1, -1)
    for (policy, _), members in groups.items():
        trajs = MinJerkTrajectory.concatenate([nbs[q].trajectory for q in members])
        times = flat - np.array([nbs[q].start_rel_s for q in members])[:, None]
        yaw = np.array([nbs[q].yaw_rad for q in members], dtype=float)
        poses = camera_poses(trajs, times, policy, yaw, cams[members[0]].T_B_C, config.min_yaw_speed_mps)
        for row, q in enumerate(members):
            T_W_C[q] = poses[row].reshape(*t.shape, 4, 4)
    return [NeighbourViews(T, cam) for T, cam in zip(T_W_C, cams, strict=True)]


def score_trajectories(trajs: MinJerkTrajectory, inputs: PlannerInputs, config: PlannerConfig,
                       yaw_policy: YawPolicy | None = None, yaw_rad=None, perception: bool = True) -> TrajectoryScores:
    """``k_goal R_goal + k_perc_eff R_perc`` of given trajectories (time 0 = now), with counts.

    ``k_perc_eff`` is ``config.perception_weight`` at the distance from ``inputs.p0_W`` to the
    goal. Yaw defaults to the configured policy from ``inputs.yaw0_rad``. The perception terms
    and counts are computed for every trajectory, also when the weight is 0, unless
    ``perception=False``: then ``r_perc`` is NaN and the counts are -1 (see :func:`plan`, which
    scores the perception of its choice alone when the weight is 0).
    """
    policy = config.yaw_policy if yaw_policy is None else yaw_policy
    yaw = inputs.yaw0_rad if yaw_rad is None else yaw_rad
    t = pose_times(trajs, config.perception.n_poses)
    r_goal = goal_reward(trajs, inputs.goal_W)
    k_perc = perception_weight(inputs, config)
    if perception:
        poses = sample_poses(trajs, t, policy, yaw, config.min_yaw_speed_mps)
        views = CameraViews.from_poses(poses, config.camera.T_B_C)
        perc = perception_scores(views, inputs.points_W, config.camera, config.perception,
                                 _neighbour_views(inputs, config, t))
        r_perc, visible, covisible = perc.r_perc, perc.visible, perc.covisible
        total = config.k_goal * r_goal + k_perc * r_perc
    else:
        r_perc, visible, covisible = np.full(trajs.n, np.nan), np.full(t.shape, -1), np.full(t.shape, -1)
        total = config.k_goal * r_goal + k_perc * np.zeros(trajs.n)  # the arithmetic of a zero-weight sum
    return TrajectoryScores(r_goal, r_perc, total, t, visible, covisible, k_perc,
                            progress_eligible(r_goal, config.progress_floor))


def perception_weight(inputs: PlannerInputs, config: PlannerConfig) -> float:
    """``k_perc_eff``: ``config.perception_weight`` at the distance from ``inputs.p0_W`` to the goal."""
    return config.perception_weight(float(np.linalg.norm(inputs.goal_W - inputs.p0_W)))


def _perception_counts(inputs: PlannerInputs, config: PlannerConfig) -> bool:
    """Whether every candidate's perception must be scored (a positive weight, or not lazy)."""
    return perception_weight(inputs, config) > 0.0 or not config.perception.lazy_when_unweighted


def _perceive(pooled: TrajectoryScores, idx: np.ndarray, pool: MinJerkTrajectory, inputs: PlannerInputs,
              config: PlannerConfig, yaw=None, *, totals: bool = True) -> TrajectoryScores:
    """``pooled`` with the perception terms, counts and (unless ``totals`` is False) totals of
    trajectories ``idx`` scored.

    ``yaw``: the pool's per-trajectory initial yaw (None: ``inputs.yaw0_rad``). Each
    trajectory's score is its own (the information kernel culls per trajectory, the sums are per
    pose), so scoring a subset gives the values that scoring the whole pool would. With no
    weight on perception the totals are already right and stay as they are (``totals=False``:
    the records of the agnostic choice).
    """
    if idx.size == 0:
        return pooled
    sub = score_trajectories(pool.take(idx), inputs, config, yaw_rad=None if yaw is None else yaw[idx])
    names = ("r_perc", "total", "visible", "covisible") if totals else ("r_perc", "visible", "covisible")
    out = {name: getattr(pooled, name).copy() for name in names}
    for name, values in out.items():
        values[idx] = getattr(sub, name)
    return replace(pooled, **out)


def progress_eligible(r_goal: np.ndarray, progress_floor: float) -> np.ndarray:
    """``(n,)`` bool: ``R_goal >= R_max - (1 - rho) |R_max|`` with ``R_max`` the best ``R_goal`` of the set.

    ``rho = progress_floor`` (0: every candidate is eligible). For ``R_max > 0`` this is
    ``R_goal >= rho R_max``; when every candidate recedes it keeps those within the same
    fraction of the least bad one.
    """
    r_goal = np.asarray(r_goal, dtype=float)
    if progress_floor <= 0.0 or r_goal.size == 0:
        return np.ones(r_goal.shape, dtype=bool)
    r_max = float(r_goal.max())
    return r_goal >= r_max - (1.0 - progress_floor) * abs(r_max)
