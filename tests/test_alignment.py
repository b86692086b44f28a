"""align(): end-to-end accuracy, provenance, gating, bad inputs and determinism."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from agent.alignment import align
from agent.alignment_solver import RobustLoss, SolverConfig
from agent.alignment_types import (
    AgentMapInput,
    AlignmentConfig,
    AlignmentStatus,
    EdgeStatus,
    GateConfig,
)
from agent.descriptors import random_descriptors
from agent.geometry import invert_transform, make_transform, rot_z, se3_log
from launch_scripts.alignment_scenes import make_scene
from protocol.config import config_to_dict, load_config
from protocol.messages import FeatureMap


def _relative_error(T_a, T_b, T_a_true, T_b_true):
    rel = invert_transform(T_a) @ T_b
    rel_true = invert_transform(T_a_true) @ T_b_true
    err = se3_log(invert_transform(rel_true) @ rel)
    return float(np.linalg.norm(rel[:3, 3] - rel_true[:3, 3])), float(np.linalg.norm(err[3:]))


def test_noise_free_exact_matches_recover_relative_poses(rng):
    scene = make_scene(rng, 4, n_shared=120, n_private=20, noise_m=0.0, cov_sigma_m=1e-4, drift_m=0.4,
                       drift_yaw_rad=0.05, prior_sigma_m=1.0, prior_sigma_rad=0.5, bit_noise=0)
    cfg = AlignmentConfig(point_sigma_floor_m=0.0, solver=SolverConfig(loss=RobustLoss.NONE))
    res = align(scene.maps, cfg)
    assert res.error is None and all(a.status is AlignmentStatus.ALIGNED for a in res.agents)
    assert all(e.status is EdgeStatus.ACCEPTED and e.n_inliers == 120 for e in res.edges)
    for i in range(4):
        for j in range(i + 1, 4):
            dt, dr = _relative_error(res.agents[i].T_W_B, res.agents[j].T_W_B, scene.T_true[i], scene.T_true[j])
            assert dt < 1e-9 and dr < 1e-9
    assert res.n_fused == 120 and np.all(res.fused.n_observers == 4)


def test_outliers_and_noise_meet_the_accuracy_target(rng):
    # 1 cm noise, 100 true matches and 30 % wrong ones (43 of 143) mixed in.
    scene = make_scene(rng, 2, n_shared=100, n_private=60, noise_m=0.01, outlier_fraction=0.3, drift_m=0.5,
                       drift_yaw_rad=np.deg2rad(3.0))
    res = align(scene.maps)
    edge = res.edges[0]
    assert edge.status is EdgeStatus.ACCEPTED and edge.n_matches >= 130
    assert 95 <= edge.n_inliers <= 100
    dt, dr = _relative_error(res.agents[0].T_W_B, res.agents[1].T_W_B, scene.T_true[0], scene.T_true[1])
    assert dt <= 0.02 and np.rad2deg(dr) <= 0.5
    assert np.all(res.fused.landmark_ids >= 0)  # no wrong match survived into a fused landmark
    assert 0.3 < edge.residual_chi2_per_dof < 2.0


def test_union_map_provenance_and_covariances(rng):
    scene = make_scene(rng, 3, n_shared=30, n_private=10, drift_m=0.1, drift_yaw_rad=0.01)
    res = align(scene.maps)
    u = res.union
    assert u.agents == ("uav00", "uav01", "uav02")
    F = res.n_fused
    assert 28 <= F <= 30  # a shared landmark may lose a match to the ratio test
    assert len(u) == F + 3 * 40 - int(u.n_observers[:F].sum())  # every input feature appears exactly once
    ids = [np.asarray(m.landmark_ids) for m in scene.maps]
    for k in range(len(u)):
        obs = [(a, i) for a, i in enumerate(u.feature_index[k]) if i >= 0]
        assert (len(obs) >= 2) == (k < F)
        assert {int(ids[a][i]) for a, i in obs} == {int(u.landmark_ids[k])}
    true = scene.landmarks_W[u.landmark_ids]
    assert np.abs(u.points_W - true).max() < 0.2
    assert np.all(np.linalg.eigvalsh(u.cov_W) > 0)
    # Fused landmarks are better known than singly observed ones.
    assert np.median(np.trace(u.cov_W[:F], axis1=1, axis2=2)) < np.median(np.trace(u.cov_W[F:], axis1=1, axis2=2))
    assert res.union.points_W.flags.writeable is False
    assert res.fused.observers(0) == ("uav00", "uav01", "uav02") and res.singles.n_observers.max() == 1


def test_result_does_not_depend_on_input_order(rng):
    scene = make_scene(rng, 4, layout="ring", n_shared=40, n_private=10, outlier_fraction=0.2)
    a = align(scene.maps)
    b = align(list(reversed(scene.maps)))
    for x, y in zip(a.agents, b.agents, strict=True):
        assert x.agent == y.agent and np.array_equal(x.T_W_B, y.T_W_B) and np.array_equal(x.pose_cov, y.pose_cov)
    assert np.array_equal(a.union.points_W, b.union.points_W)
    assert np.array_equal(a.union.feature_index, b.union.feature_index)


_CHILD = textwrap.dedent("""
    import sys, numpy as np
    from launch_scripts.alignment_scenes import make_scene
    from agent.alignment import align
    scene = make_scene(np.random.default_rng(5), 4, layout="ring", n_shared=60, n_private=20,
                       outlier_fraction=0.25, drift_m=0.3, drift_yaw_rad=0.03)
    maps = scene.maps if sys.argv[1] == "fwd" else scene.maps[::-1]
    r = align(maps)
    arrays = [a.T_W_B for a in r.agents] + [a.pose_cov for a in r.agents] + [r.union.points_W, r.union.cov_W]
    sys.stdout.write(np.concatenate([np.ravel(x) for x in arrays]).tobytes().hex())
""")


def test_two_processes_agree_bit_for_bit():
    outs = [subprocess.run([sys.executable, "-c", _CHILD, order], capture_output=True, text=True, check=True).stdout
            for order in ("fwd", "rev")]
    assert len(outs[0]) > 1000 and outs[0] == outs[1]


def _map(agent, m=20, rng=None, **kw):
    rng = rng or np.random.default_rng(0)
    base = dict(agent=agent, T_W_B=np.eye(4), pose_cov=np.eye(6) * 0.01, descriptors=random_descriptors(m, rng),
                points_B=rng.normal(size=(m, 3)), point_cov_B=np.broadcast_to(np.eye(3) * 1e-4, (m, 3, 3)).copy())
    base.update(kw)
    return AgentMapInput(**base)


def test_bad_inputs_give_a_clear_result_without_raising(rng):
    assert align([]).agents == () and len(align([]).union) == 0
    lone = align([_map("a")])
    assert lone.agents[0].status is AlignmentStatus.NO_EDGE and lone.agents[0].reason == "no other agent"
    assert len(lone.union) == 20  # its own features still make a map
    empty = align([_map("a", 0), _map("b", 0)])
    assert [a.status for a in empty.agents] == [AlignmentStatus.NO_EDGE] * 2
    nan_pose = np.eye(4)
    nan_pose[0, 3] = np.nan
    res = align([_map("a", T_W_B=nan_pose), _map("b", T_W_B=np.ones((3, 3))), _map("c", descriptors=[1, 2]),
                 _map("d")])
    assert [a.status for a in res.agents[:3]] == [AlignmentStatus.INVALID_INPUT] * 3
    assert all(a.reason for a in res.agents[:3]) and res.error is None
    pts = _map("e").points_B.copy()
    pts[3] = np.nan
    dropped = align([_map("e", points_B=pts)])
    assert dropped.agents[0].n_dropped == 1 and dropped.agents[0].n_features == 19
    dup = align([_map("f", seq=3), _map("f", seq=3)])
    assert dup.agents[0].status is AlignmentStatus.INVALID_INPUT


def test_single_shared_feature_and_collinear_matches_form_no_edge(rng):
    scene = make_scene(rng, 2, n_shared=1, n_private=30)
    res = align(scene.maps)
    assert res.edges[0].status is EdgeStatus.TOO_FEW_MATCHES
    assert all(a.status is AlignmentStatus.NO_EDGE and np.all(a.xi == 0) for a in res.agents)
    # Collinear shared landmarks: the rotation about their line is not observable.
    line = np.outer(np.linspace(2, 6, 40), [1.0, 0.2, 0.1]) + np.array([0.0, 0.0, 1.0])
    desc = random_descriptors(40, rng)
    T1 = make_transform(np.eye(3), [0.5, 0, 0])
    maps = [_map("a", m=40, descriptors=desc, points_B=line),
            _map("b", m=40, descriptors=desc, points_B=line - [0.5, 0, 0], T_W_B=T1)]
    res = align(maps)
    assert res.edges[0].status is EdgeStatus.DEGENERATE
    assert all(a.status is AlignmentStatus.NOT_OBSERVABLE for a in res.agents)


@pytest.mark.parametrize("corrupt", ["offset", "rotated", "random_descriptors"])
def test_wildly_wrong_neighbour_is_rejected_and_does_not_move_the_others(rng, corrupt):
    scene = make_scene(rng, 3, n_shared=60, n_private=10, drift_m=0.05, drift_yaw_rad=0.005)
    maps = list(scene.maps)
    bad = maps[2]
    if corrupt == "offset":
        maps[2] = dataclasses.replace(bad, T_W_B=make_transform(np.eye(3), [5.0, -2.0, 0.0]) @ bad.T_W_B)
    elif corrupt == "rotated":
        maps[2] = dataclasses.replace(bad, T_W_B=make_transform(rot_z(np.pi / 3), np.zeros(3)) @ bad.T_W_B)
    else:
        maps[2] = dataclasses.replace(bad, descriptors=random_descriptors(len(bad.points_B), rng))
    res = align(maps)
    ref = align(maps[:2])  # what the two good agents agree on without the bad one
    expected = AlignmentStatus.NO_EDGE if corrupt == "random_descriptors" else AlignmentStatus.REJECTED
    assert res.agent("uav02").status is expected and np.all(res.agent("uav02").xi == 0)
    for a in ("uav00", "uav01"):
        assert res.agent(a).status is AlignmentStatus.ALIGNED
        assert np.abs(res.agent(a).xi - ref.agent(a).xi).max() < 1e-9


def test_chi2_gate_uses_the_claimed_covariances(rng):
    # A 0.5 m relative drift is plausible for a VIO claiming 0.3 m, not for one claiming 1 cm.
    drift = np.array([[0.0, 0, 0], [0.5, 0, 0]])
    gate = AlignmentConfig(gate=GateConfig(chi2_threshold=35.9))
    honest = make_scene(rng, 2, n_shared=50, drift_m=drift, drift_yaw_rad=np.zeros(2), prior_sigma_m=0.3)
    assert align(honest.maps, gate).edges[0].status is EdgeStatus.ACCEPTED
    tight = make_scene(rng, 2, n_shared=50, drift_m=drift, drift_yaw_rad=np.zeros(2), prior_sigma_m=0.01)
    res = align(tight.maps, gate)
    assert res.edges[0].status is EdgeStatus.INCONSISTENT and res.edges[0].gate_chi2 > 100
    assert all(a.status is AlignmentStatus.REJECTED for a in res.agents)
    assert align(tight.maps).edges[0].status is EdgeStatus.ACCEPTED  # default gate: size caps only


def test_from_feature_map_and_config_from_toml(tmp_path, rng):
    scene = make_scene(rng, 2, n_shared=30)
    m = scene.maps[0]
    msg = FeatureMap(agent=m.agent, seq=4, stamp_ns=10, T_W_B=m.T_W_B, pose_cov=m.pose_cov,
                     descriptors=m.descriptors, points_B=m.points_B, point_cov_B=m.point_cov_B,
                     landmark_ids=m.landmark_ids)
    inp = AgentMapInput.from_feature_map(msg)
    assert inp.seq == 4 and np.array_equal(inp.points_B, m.points_B)
    res = align([inp, scene.maps[1]])
    assert res.any_aligned
    path = tmp_path / "covis.toml"
    path.write_text('[alignment]\nseed = 3\n[alignment.solver]\nloss = "cauchy"\n[alignment.gate]\n'
                    'chi2_threshold = 30.0\n')
    cfg = load_config(AlignmentConfig, path, section="alignment")
    assert cfg.seed == 3 and cfg.solver.loss is RobustLoss.CAUCHY and cfg.gate.chi2_threshold == 30.0
    assert config_to_dict(cfg)["solver"]["loss"] == "cauchy"
