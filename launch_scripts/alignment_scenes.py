"""Synthetic alignment scenes with ground truth, and an independent scipy solve of the joint problem.

Used by the alignment tests and by ``covis bench alignment``:

* :func:`make_scene`: agents on a circle sharing landmarks (all of them, or each pair of ring
  neighbours), known injected drifts, optional wrong matches, and the solver problem built
  from the true correspondences;
* :func:`make_swarm_scene`: a swarm spread over a floor, each agent's map the landmarks it
  sees in a 1 s window around its view point, so that only nearby agents share features;
* :func:`scipy_solve`: the un-reduced problem solved by ``scipy.optimize.least_squares``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from agent.alignment_solver import AlignmentProblem
from agent.alignment_types import AgentMapInput
from agent.descriptors import flip_bits, random_descriptors
from agent.geometry import invert_transform, make_transform, rot_z, transform_points

# --- synthetic scenes --------------------------------------------------------------------


@dataclass
class Scene:
    """A synthetic alignment problem with its ground truth.

    ``T_true``, ``T_est (N, 4, 4)``: true and drifted poses; ``landmarks_W (L, 3)``;
    ``maps``: the agents' inputs; ``problem``: the solver problem built from the true
    correspondences of the shared landmarks (no matching involved).
    """

    T_true: np.ndarray
    T_est: np.ndarray
    landmarks_W: np.ndarray
    maps: list[AgentMapInput]
    problem: AlignmentProblem


def make_scene(
    rng: np.random.Generator,
    n_agents: int = 2,
    *,
    layout: str = "all",
    n_shared: int = 100,
    n_private: int = 20,
    noise_m: float = 0.01,
    cov_sigma_m: float | None = None,
    drift_m: float | np.ndarray = 0.2,
    drift_yaw_rad: float | np.ndarray = 0.02,
    prior_sigma_m: float | np.ndarray = 0.3,
    prior_sigma_rad: float | np.ndarray = 0.05,
    outlier_fraction: float = 0.0,
    bit_noise: int = 12,
) -> Scene:
    """Agents on a circle at 1.5 m height, landmarks 2-6 m away, drifted pose estimates.

    ``layout="all"``: ``n_shared`` landmarks seen by every agent; ``"ring"``: each pair of
    neighbours (i, i+1) shares its own ``n_shared``. Each agent also sees ``n_private``
    landmarks of its own. ``drift_m`` / ``drift_yaw_rad``: scalars give random directions and
    signs of that size per agent, arrays ``(N, 3)`` / ``(N,)`` give the drifts exactly
    (``T_est = D T_true`` with ``D`` a yaw and a translation in W). Features are the true
    body-frame points plus isotropic ``noise_m`` noise; their covariance is
    ``cov_sigma_m^2 I`` (default ``noise_m``). ``outlier_fraction`` of each pair's matches are
    wrong: features carrying the descriptor of another agent's private landmark, 0.2-1.5 m
    from it (within the spatial gate, so only verification can reject them).
    """
    N = n_agents
    radius = 0.3 + 0.3 * N
    ang = 2 * np.pi * np.arange(N) / N
    pos = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.full(N, 1.5)], axis=1)
    T_true = make_transform(rot_z(ang + np.pi / 2), pos)
    if np.ndim(drift_m) == 0:
        d = rng.normal(size=(N, 3))
        drift_t = drift_m * d / np.linalg.norm(d, axis=1, keepdims=True)
    else:
        drift_t = np.asarray(drift_m, dtype=float).reshape(N, 3)
    drift_y = (np.where(rng.random(N) < 0.5, -1.0, 1.0) * drift_yaw_rad if np.ndim(drift_yaw_rad) == 0
               else np.asarray(drift_yaw_rad, dtype=float).reshape(N))
    T_est = make_transform(rot_z(drift_y), drift_t) @ T_true

    groups = [tuple(range(N))] if layout == "all" or N == 2 else [(i, (i + 1) % N) for i in range(N)]
    points, seen_by = [], []
    for g in groups:
        centre = pos[list(g)].mean(axis=0)
        outward = np.array([centre[0], centre[1], 0.0])
        outward = outward / np.linalg.norm(outward) if np.linalg.norm(outward) > 1e-9 else np.array([1.0, 0, 0])
        points.append(centre + 3.5 * outward + rng.uniform(-2.0, 2.0, (n_shared, 3)) * [1, 1, 0.6])
        seen_by += [g] * n_shared
    for i in range(N):
        out = np.array([np.cos(ang[i]), np.sin(ang[i]), 0.0])
        points.append(pos[i] + 3.5 * out + rng.uniform(-2.0, 2.0, (n_private, 3)) * [1, 1, 0.6])
        seen_by += [(i,)] * n_private
    landmarks = np.concatenate(points)
    L = landmarks.shape[0]
    desc = random_descriptors(L, rng)
    sigma = noise_m if cov_sigma_m is None else cov_sigma_m
    psig_m = np.broadcast_to(np.asarray(prior_sigma_m, dtype=float), (N,))
    psig_r = np.broadcast_to(np.asarray(prior_sigma_rad, dtype=float), (N,))

    feats = [[] for _ in range(N)]  # (landmark id, position in W, descriptor source id)
    for k, g in enumerate(seen_by):
        for i in g:
            feats[i].append((k, landmarks[k], k))
    if outlier_fraction > 0:
        n_out = round(outlier_fraction / (1 - outlier_fraction) * n_shared)
        private = {i: [k for k, g in enumerate(seen_by) if g == (i,)] for i in range(N)}
        for g in groups:
            i, j = g[0], g[1]
            for k in private[i][:n_out]:
                # A look-alike 0.2-1.5 m from the landmark whose descriptor it carries: inside the
                # spatial gate, so matching keeps it and RANSAC has to reject it.
                step = rng.normal(size=3)
                wrong = landmarks[k] + rng.uniform(0.2, 1.5) * step / np.linalg.norm(step)
                feats[j].append((-1, wrong, k))

    maps = []
    obs_agent, obs_lm, obs_z = [], [], []
    shared_ids = {k: n for n, k in enumerate(sorted({k for k, g in enumerate(seen_by) if len(g) > 1}))}
    for i in range(N):
        order = rng.permutation(len(feats[i]))
        ids = np.array([feats[i][o][0] for o in order], dtype=np.int64)
        pw = np.array([feats[i][o][1] for o in order])
        src = np.array([feats[i][o][2] for o in order])
        p_B = transform_points(invert_transform(T_true[i]), pw) + rng.normal(0.0, noise_m, pw.shape)
        cov_B = np.broadcast_to(sigma**2 * np.eye(3), (len(ids), 3, 3)).copy()
        prior = np.diag([psig_m[i] ** 2] * 3 + [psig_r[i] ** 2] * 3)
        maps.append(AgentMapInput(agent=f"uav{i:02d}", T_W_B=T_est[i], pose_cov=prior,
                                  descriptors=flip_bits(desc[src], bit_noise, rng), points_B=p_B,
                                  point_cov_B=cov_B, landmark_ids=ids))
        for f, k in enumerate(ids):
            if k in shared_ids:
                obs_agent.append(i)
                obs_lm.append(shared_ids[k])
                obs_z.append(p_B[f])
    M = len(obs_agent)
    problem = AlignmentProblem(
        T_W_B=T_est,
        prior_info=np.stack([np.linalg.inv(m.pose_cov) for m in maps]),
        obs_agent=np.array(obs_agent, dtype=np.int64),
        obs_landmark=np.array(obs_lm, dtype=np.int64),
        obs_p_B=np.array(obs_z),
        obs_info=np.broadcast_to(np.eye(3) / sigma**2, (M, 3, 3)).copy(),
        n_landmarks=len(shared_ids),
    )
    return Scene(T_true, T_est, landmarks, maps, problem)


def make_swarm_scene(
    rng: np.random.Generator,
    n_agents: int,
    *,
    features: int = 300,
    spacing_m: float = 4.5,
    view_radius_m: float = 3.5,
    drift_m: float = 0.02,
    drift_yaw_rad: float = np.deg2rad(0.2),
    noise_m: float = 0.01,
    prior_sigma_m: float = 0.3,
    prior_sigma_rad: float = 0.05,
    bit_noise: int = 12,
) -> Scene:
    """A swarm over a floor: each agent maps the ``features`` landmarks nearest its view point.

    View points lie on a grid ``spacing_m`` apart (2 columns of agents for more than two) at
    1.5 m height; each agent stands 3 m behind its view point looking at it (+y). Landmarks fill
    the volume at a density that puts ``features`` of them within ``view_radius_m`` of a view
    point, so each agent's map is what it sees in a 1 s window. With the defaults, grid
    neighbours share ~50 landmarks and agents two cells apart none: in an 8-agent swarm 10 of
    the 28 pairs are covisible. Drift, noise and priors as in :func:`make_scene`
    (``problem`` is built from the true correspondences of landmarks seen by two or more).
    """
    N = n_agents
    cols = N if N <= 2 else int(np.ceil(N / 2))
    gx, gy = np.arange(N) % cols, np.arange(N) // cols
    focus = np.stack([gx * spacing_m, gy * spacing_m, np.full(N, 1.5)], axis=1)
    lo = focus.min(axis=0) - view_radius_m - 1.0
    hi = focus.max(axis=0) + view_radius_m + 1.0
    density = features / (4.0 / 3.0 * np.pi * view_radius_m**3)
    landmarks = rng.uniform(lo, hi, (int(density * np.prod(hi - lo)), 3))
    desc = random_descriptors(landmarks.shape[0], rng)
    yaw = np.full(N, np.pi / 2)
    T_true = make_transform(rot_z(yaw), focus - [0.0, 3.0, 0.0])
    d = rng.normal(size=(N, 3))
    drift_t = drift_m * d / np.linalg.norm(d, axis=1, keepdims=True)
    drift_y = np.where(rng.random(N) < 0.5, -1.0, 1.0) * drift_yaw_rad
    T_est = make_transform(rot_z(drift_y), drift_t) @ T_true
    prior = np.diag([prior_sigma_m**2] * 3 + [prior_sigma_rad**2] * 3)
    maps, seen = [], []
    for i in range(N):
        near = np.argsort(np.linalg.norm(landmarks - focus[i], axis=1), kind="stable")[:features]
        ids = near[rng.permutation(near.size)]
        p_B = transform_points(invert_transform(T_true[i]), landmarks[ids]) + rng.normal(0.0, noise_m, (ids.size, 3))
        cov = np.broadcast_to(noise_m**2 * np.eye(3), (ids.size, 3, 3)).copy()
        maps.append(AgentMapInput(agent=f"uav{i:02d}", T_W_B=T_est[i], pose_cov=prior,
                                  descriptors=flip_bits(desc[ids], bit_noise, rng), points_B=p_B, point_cov_B=cov,
                                  landmark_ids=ids.astype(np.int64)))
        seen.append(ids)
    return Scene(T_true, T_est, landmarks, maps, _true_problem(maps, seen, noise_m))


def _true_problem(maps: list[AgentMapInput], seen: list[np.ndarray], sigma_m: float) -> AlignmentProblem:
    """The solver problem of the landmarks seen by two or more agents, from the true ids."""
    all_ids = np.concatenate(seen)
    uniq, counts = np.unique(all_ids, return_counts=True)
    shared = uniq[counts >= 2]
    obs_agent, obs_lm, obs_z = [], [], []
    for i, ids in enumerate(seen):
        k = np.flatnonzero(np.isin(ids, shared))
        obs_agent.append(np.full(k.size, i))
        obs_lm.append(np.searchsorted(shared, ids[k]))
        obs_z.append(np.asarray(maps[i].points_B)[k])
    M = int(sum(a.size for a in obs_agent))
    return AlignmentProblem(
        T_W_B=np.stack([m.T_W_B for m in maps]), prior_info=np.stack([np.linalg.inv(m.pose_cov) for m in maps]),
        obs_agent=np.concatenate(obs_agent).astype(np.int64), obs_landmark=np.concatenate(obs_lm).astype(np.int64),
        obs_p_B=np.concatenate(obs_z), obs_info=np.broadcast_to(np.eye(3) / sigma_m**2, (M, 3, 3)).copy(),
        n_landmarks=int(shared.size))


# --- the independent scipy reference -------------------------------------------------------


def _twist_matrix(xi: np.ndarray) -> np.ndarray:
    rho, phi = xi[:3], xi[3:]
    X = np.zeros((4, 4))
    X[:3, :3] = [[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]]
    X[:3, 3] = rho
    return X


def scipy_solve(problem: AlignmentProblem, *, tol: float = 1e-14) -> tuple[np.ndarray, np.ndarray, dict]:
    """Solve the un-reduced problem with ``scipy.optimize.least_squares``; ``(xi, landmarks, info)``.

    Written independently of :mod:`agent.alignment_solver`: poses by ``scipy.linalg.expm`` of
    the twist matrix, residuals whitened by Cholesky factors (``|L^T r|^2 = r^T Lambda r``),
    the Jacobian by central differences over its sparsity pattern, no robust loss. (Central
    differences and tight LSMR tolerances matter: with the defaults the trust-region
    iteration stalls ~1e-3 short of the optimum along the weakly constrained consensus-frame
    directions.)
    """
    N, K = problem.n_agents, int(problem.n_landmarks)
    a, k = np.asarray(problem.obs_agent), np.asarray(problem.obs_landmark)
    M = a.size
    Lm = np.linalg.cholesky(problem.obs_info)  # info = L L^T
    Lp = np.linalg.cholesky(problem.prior_info)
    T0 = np.asarray(problem.T_W_B)
    z = np.asarray(problem.obs_p_B)

    def residuals(x: np.ndarray) -> np.ndarray:
        xi = x[: 6 * N].reshape(N, 6)
        p = x[6 * N :].reshape(K, 3)
        T = np.stack([scipy.linalg.expm(_twist_matrix(xi[i])) @ T0[i] for i in range(N)])
        Tinv = np.linalg.inv(T)
        q = np.einsum("mij,mj->mi", Tinv[a, :3, :3], p[k]) + Tinv[a, :3, 3]
        rm = np.einsum("mji,mj->mi", Lm, q - z)
        rp = np.einsum("nji,nj->ni", Lp, xi)
        return np.concatenate([rp.ravel(), rm.ravel()])

    sparsity = lil_matrix((6 * N + 3 * M, 6 * N + 3 * K), dtype=int)
    for i in range(N):
        sparsity[6 * i : 6 * i + 6, 6 * i : 6 * i + 6] = 1
    for o in range(M):
        rows = slice(6 * N + 3 * o, 6 * N + 3 * o + 3)
        sparsity[rows, 6 * a[o] : 6 * a[o] + 6] = 1
        sparsity[rows, 6 * N + 3 * k[o] : 6 * N + 3 * k[o] + 3] = 1
    pw = np.einsum("mij,mj->mi", T0[a, :3, :3], z) + T0[a, :3, 3]
    p0 = np.zeros((K, 3))
    np.add.at(p0, k, pw)
    p0 /= np.bincount(k, minlength=K)[:, None]
    x0 = np.concatenate([np.zeros(6 * N), p0.ravel()])
    t0 = time.perf_counter()
    sol = least_squares(residuals, x0, jac="3-point", jac_sparsity=sparsity, method="trf", x_scale="jac",
                        ftol=tol, xtol=tol, gtol=tol, max_nfev=200, tr_options={"atol": 1e-15, "btol": 1e-15})
    elapsed = time.perf_counter() - t0
    info = {"nfev": int(sol.nfev), "njev": int(sol.njev or 0), "time_s": elapsed, "status": int(sol.status),
            "cost": float(sol.cost)}
    return sol.x[: 6 * N].reshape(N, 6), sol.x[6 * N :].reshape(K, 3), info
