"""Spatially gated matching: the definition, the sorted-grid kernel, the out-of-gate probe, and align() with it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agent.alignment import align
from agent.alignment_jit import Backend
from agent.alignment_types import AlignmentConfig, AlignmentStatus, EdgeStatus, GateConfig
from agent.descriptors import flip_bits, hamming_distances, random_descriptors
from agent.geometry import invert_transform, make_transform
from agent.matching import MatchingConfig, match_descriptors
from agent.spatial_matching import (
    SpatialGateConfig,
    extents_overlap,
    gate_mask,
    match_gated,
    match_pair,
    probe_outside_gate,
)
from launch_scripts.alignment_scenes import make_scene, make_swarm_scene
from protocol.config import config_from_dict
from protocol.errors import ConfigError

UNGATED = AlignmentConfig(spatial_gate=SpatialGateConfig(enabled=False))


def _loop_reference(da, db, allowed, cfg: MatchingConfig):
    """The matching rules written out pair by pair (independent of the vectorised code)."""
    d = hamming_distances(da, db).astype(int)
    m, n = d.shape
    inf = float("inf")

    def best_two(values):  # (index of the best, best, second best) with the first index on ties
        b, bi, s = inf, -1, inf
        for idx, v in values:
            if v < b:
                b, bi, s = v, idx, b
            elif v < s:
                s = v
        return bi, b, s

    rows = [best_two([(j, d[i, j]) for j in range(n) if allowed[i, j]]) for i in range(m)]
    cols = [best_two([(i, d[i, j]) for i in range(m) if allowed[i, j]]) for j in range(n)]
    out = []
    for i, (j, best, second) in enumerate(rows):
        if j < 0 or best > cfg.max_hamming or not best < cfg.ratio * second or not best < cfg.ratio * cols[j][2]:
            continue
        if cfg.mutual and cols[j][0] != i:
            continue
        out.append((i, j, best))
    if not cfg.mutual:
        picked = [j for _, j, _ in out]
        out = [o for o in out if picked.count(o[1]) == 1]
    return out


def _random_case(rng):
    m, n = (int(k) for k in rng.integers(0, 40, 2))
    base = random_descriptors(max(m, n, 1), rng)
    # Few distinct sources and small flips: many near-duplicates and exact ties.
    da = flip_bits(base[rng.integers(0, max(m, n, 1) // 3 + 1, m)], rng.integers(0, 30, m), rng) if m else base[:0]
    db = flip_bits(base[rng.integers(0, max(m, n, 1) // 3 + 1, n)], rng.integers(0, 30, n), rng) if n else base[:0]
    pa, pb = rng.uniform(0, 5, (m, 3)), rng.uniform(0, 5, (n, 3))
    cfg = MatchingConfig(ratio=float(rng.choice([0.5, 0.8, 1.0])), mutual=bool(rng.random() < 0.7),
                         max_hamming=int(rng.choice([20, 64, 256])))
    return da, pa, db, pb, cfg


def test_masked_matching_equals_the_rules_written_out(rng):
    for _ in range(60):
        da, pa, db, pb, cfg = _random_case(rng)
        for radius in (None, 0.8, 2.5):
            allowed = np.ones((len(pa), len(pb)), bool) if radius is None else gate_mask(pa, pb, radius)
            ref = _loop_reference(da, db, allowed, cfg)
            for backend in Backend:
                got, cand = match_gated(da, pa, db, pb, radius, cfg, backend)
                assert list(zip(got.idx_a.tolist(), got.idx_b.tolist(), got.distance.tolist(), strict=True)) == ref
                assert cand == int(np.count_nonzero(allowed))  # every pair within the gate, and only those
            if radius is not None:
                m = match_descriptors(da, db, cfg, allowed)
                assert [(int(a), int(b)) for a, b in zip(m.idx_a, m.idx_b, strict=True)] == [r[:2] for r in ref]


def test_grid_finds_exactly_the_pairs_within_the_gate_at_any_scale(rng):
    cfg = MatchingConfig(max_hamming=256, ratio=1.0)
    for scale, radius in ((1e-3, 1e-3), (1.0, 3.0), (1e4, 1.0), (1.0, 1e3)):
        pa = rng.normal(0, scale, (200, 3))
        pb = np.concatenate([pa[:100] + rng.normal(0, radius / 2, (100, 3)), rng.normal(0, scale, (100, 3))])
        pb[0] = pa[0] + [radius, 0.0, 0.0]  # exactly on the gate: inside (<=)
        desc = random_descriptors(200, rng)
        for backend in Backend:
            _, cand = match_gated(desc, pa, desc, pb, radius, cfg, backend)
            assert cand == int(np.count_nonzero(gate_mask(pa, pb, radius)))
    # Far outliers stretch the grid; cells grow instead of the key range overflowing.
    pb[5] = [1e12, -1e12, 3e11]
    _, cand = match_gated(desc, pa, desc, pb, 1.0, cfg)
    assert cand == int(np.count_nonzero(gate_mask(pa, pb, 1.0)))


def test_queries_above_the_grid_within_reach_visit_only_its_cells(rng):
    """Queries beside and above the other map's last column, out to the reach: the grid walk's
    borders (an off-centre column's z range of cells can start past the grid; a flight in the
    outdoor world crashed in the compiled kernel there, eval planning seeds 47 and 93, aware).
    The kernel's Python twin (bounds-checked by Python) and the compiled kernel must both
    count exactly the pairs in the gate."""
    from agent.spatial_matching import _FAR, _NO_INDEX, _gated_candidates

    kernel = getattr(_gated_candidates, "py_func", _gated_candidates)
    radius = 2.0
    # A slab 0.95 cells thick (cell = radius / 2 = 1 m): past its top a query's reach spans two more cells.
    pb = np.c_[rng.uniform(0, 10, 60), rng.uniform(0, 10, 60), rng.uniform(0, 0.95, 60)]
    pb[0, 2], pb[1, 2] = 0.0, 0.95
    pb[2, :2] = 9.99
    hi_x = float(pb[:, 0].max())  # queries beside the last column, as far out as the reach goes
    # Above the top corner, up to the reach: the off-centre columns' z cells start past the grid.
    pa = np.c_[rng.uniform(hi_x + 1.8, hi_x + 1.99, 40), rng.uniform(9.2, 9.9, 40), rng.uniform(2.8, 2.95, 40)]
    wa, wb = random_descriptors(40, rng).view(np.uint64), random_descriptors(60, rng).view(np.uint64)
    rows = [np.full(40, v, np.int64) for v in (_FAR, _NO_INDEX, _FAR)]
    cols = [np.full(60, v, np.int64) for v in (_FAR, _NO_INDEX, _FAR)]
    cand = kernel(wa, pa, wb, pb, radius, *rows, *cols)
    assert cand == int(np.count_nonzero(gate_mask(pa, pb, radius)))
    cfg = MatchingConfig(max_hamming=256, ratio=1.0)
    for backend in Backend:  # and the compiled kernel agrees
        assert match_gated(wa.view(np.uint8), pa, wb.view(np.uint8), pb, radius, cfg, backend)[1] == cand


def test_probe_kernel_equals_numpy(rng):
    gate = SpatialGateConfig(radius_m=1.5, probe_features=16)
    for _ in range(60):
        da, pa, db, pb, cfg = _random_case(rng)
        assert (probe_outside_gate(da, pa, db, pb, gate, cfg, Backend.COMPILED)
                == probe_outside_gate(da, pa, db, pb, gate, cfg, Backend.NUMPY))


@pytest.mark.parametrize("drift_m", [0.5, 1.0, 2.0])
def test_gated_matching_equals_ungated_when_the_true_matches_are_inside(rng, drift_m):
    scene = make_swarm_scene(rng, 4, features=250, drift_m=drift_m / 2, drift_yaw_rad=np.deg2rad(1.0))
    gated, ungated = align(scene.maps), align(scene.maps, UNGATED)
    covisible = 0
    for e, u in zip(gated.edges, ungated.edges, strict=True):
        if u.status is EdgeStatus.ACCEPTED:
            covisible += 1
            assert e.status is EdgeStatus.ACCEPTED and e.n_matches == u.n_matches and e.n_inliers == u.n_inliers
            assert e.n_candidates < u.n_candidates and not e.ungated
    assert covisible >= 3
    for x, y in zip(gated.agents, ungated.agents, strict=True):
        assert x.status is y.status and np.array_equal(x.xi, y.xi)  # same matches, same draws: the same bits
    assert np.array_equal(gated.union.points_W, ungated.union.points_W)


def test_a_two_metre_drift_is_still_matched_and_aligned(rng):
    drift = np.array([[0.0, 0.0, 0.0], [1.4, -1.4, 0.3]])  # 2 m relative
    scene = make_scene(rng, 2, n_shared=80, n_private=40, drift_m=drift, drift_yaw_rad=np.array([0.0, 0.02]))
    res = align(scene.maps)
    edge = res.edges[0]
    assert edge.status is EdgeStatus.ACCEPTED and not edge.ungated and edge.n_inliers >= 75
    rel = invert_transform(res.agents[0].T_W_B) @ res.agents[1].T_W_B
    rel_true = invert_transform(scene.T_true[0]) @ scene.T_true[1]
    assert np.linalg.norm(rel[:3, 3] - rel_true[:3, 3]) < 0.01


def test_a_drift_beyond_the_gate_escalates_to_ungated_matching(rng):
    drift = np.array([[0.0, 0.0, 0.0], [4.0, 1.0, 0.0]])  # beyond the 3 m gate and the 3 m correction cap
    scene = make_scene(rng, 2, n_shared=80, n_private=40, drift_m=drift, drift_yaw_rad=np.zeros(2))
    res = align(scene.maps)
    edge = res.edges[0]
    assert edge.ungated and edge.status is EdgeStatus.INCONSISTENT and edge.correction_m > 3.0
    assert all(a.status is AlignmentStatus.REJECTED for a in res.agents)
    # The spatial gate does not cap what alignment may correct: allow 6 m and the pair is aligned.
    wide = AlignmentConfig(gate=GateConfig(max_correction_m=6.0))
    res = align(scene.maps, wide)
    assert res.edges[0].status is EdgeStatus.ACCEPTED and res.edges[0].ungated
    # Without the probe the gate is hard: nothing within 3 m, no edge.
    hard = AlignmentConfig(gate=GateConfig(max_correction_m=6.0), spatial_gate=SpatialGateConfig(probe_features=0))
    assert align(scene.maps, hard).edges[0].status is EdgeStatus.TOO_FEW_MATCHES


def test_distant_maps_are_not_compared(rng):
    scene = make_swarm_scene(rng, 2, features=100)
    far = dataclasses.replace(scene.maps[1], T_W_B=make_transform(np.eye(3), [40.0, 0.0, 0.0]) @ scene.maps[1].T_W_B,
                              descriptors=random_descriptors(100, rng))
    res = align([scene.maps[0], far])
    assert res.edges[0].status is EdgeStatus.NO_OVERLAP and res.edges[0].n_candidates == 0
    assert all(a.status is AlignmentStatus.NO_EDGE for a in res.agents)
    box = (np.zeros(3), np.ones(3))
    assert extents_overlap(box, (np.full(3, 3.9), np.full(3, 5.0)), 3.0)
    assert not extents_overlap(box, (np.array([4.1, 0, 0]), np.full(3, 5.0)), 3.0)
    assert not extents_overlap(None, box, 3.0)


def test_matching_work_is_proportional_to_plausible_pairs(rng):
    scene = make_swarm_scene(rng, 8, features=300)
    res = align(scene.maps)
    total = sum(e.n_candidates for e in res.edges)
    assert total < 0.1 * 28 * 300 * 300
    assert sum(e.status is EdgeStatus.NO_OVERLAP for e in res.edges) >= 1
    assert 8 <= sum(e.status is EdgeStatus.ACCEPTED for e in res.edges) <= 14
    gm = match_pair(np.asarray(scene.maps[0].descriptors), np.zeros((300, 3)), np.asarray(scene.maps[1].descriptors),
                    np.zeros((300, 3)), SpatialGateConfig(enabled=False), MatchingConfig())
    assert gm.ungated and gm.n_candidates == 300 * 300


def test_spatial_gate_config_validates_and_loads():
    cfg = config_from_dict(AlignmentConfig, {"spatial_gate": {"radius_m": 2.0, "probe_features": 0},
                                             "backend": "numpy"})
    assert cfg.spatial_gate.radius_m == 2.0 and cfg.spatial_gate.probe_features == 0 and cfg.backend is Backend.NUMPY
    with pytest.raises(ConfigError, match="radius_m"):
        SpatialGateConfig(radius_m=0.0)
    with pytest.raises(ConfigError, match="radius_m"):
        SpatialGateConfig(radius_m=float("inf"))
    with pytest.raises(ConfigError, match="probe_min_matches"):
        SpatialGateConfig(probe_min_matches=0)
