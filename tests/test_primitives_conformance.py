"""Conformance with the T-RO reference vectors (shared/reference/min_jerk_vectors.json).

Tolerances are those of the vectors' README. Input feasibility uses the same recursive
algorithm, so verdicts must match exactly; the plane test is compared with the
domain-restricted verdict (the reference Python over-reports, see the README).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agent.feasibility import (
    DynamicLimits,
    HalfSpace,
    InputFeasibility,
    input_feasibility,
    min_plane_distance,
    position_feasible,
    thrust,
    thrust_direction_rate_norm,
)
from agent.primitives import MinJerkTrajectory


@pytest.fixture(scope="module")
def vectors():
    path = Path(__file__).resolve().parents[2] / "shared" / "reference" / "min_jerk_vectors.json"
    if not path.is_file():
        pytest.fail(f"reference vectors not found at {path}")
    return json.loads(path.read_text())


def _end(value):
    if value is None:
        return None
    return np.array([np.nan if x is None else x for x in value], dtype=float)


def _build(case) -> MinJerkTrajectory:
    i = case["inputs"]
    return MinJerkTrajectory.from_boundary(i["p0"], i["v0"], i["a0"], [i["pf"]], i["T"],
                                           vf=_end(i["vf"]), af=_end(i["af"]))


@pytest.fixture(scope="module")
def batch(vectors):
    """All cases as one batch, solved in one call (per-case free masks differ)."""
    cases = vectors["cases"]
    pf = np.array([c["inputs"]["pf"] for c in cases])
    vf = np.array([_end(c["inputs"]["vf"]) if c["inputs"]["vf"] is not None else [np.nan] * 3 for c in cases])
    af = np.array([_end(c["inputs"]["af"]) if c["inputs"]["af"] is not None else [np.nan] * 3 for c in cases])
    return MinJerkTrajectory.from_boundary(
        np.array([c["inputs"]["p0"] for c in cases]), np.array([c["inputs"]["v0"] for c in cases]),
        np.array([c["inputs"]["a0"] for c in cases]), pf, np.array([c["inputs"]["T"] for c in cases]), vf=vf, af=af,
    )


def test_every_mode_is_covered(vectors):
    modes = {c["mode"] for c in vectors["cases"]}
    assert modes == {"full", "free_vel", "free_acc", "free_both", "mixed_axes"}
    assert len(vectors["cases"]) == 300


def test_coefficients_and_costs(vectors, batch):
    for k, case in enumerate(vectors["cases"]):
        single = _build(case)
        for name in ("alpha", "beta", "gamma"):
            ref = np.array(case["coefficients"][name])
            for got in (getattr(single, name)[0], getattr(batch, name)[k]):
                np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9 * (1 + np.abs(ref)).max(),
                                           err_msg=f"case {case['id']} {name}")
        np.testing.assert_allclose(batch.cost()[k], case["cost"], rtol=1e-9)
        np.testing.assert_allclose(batch.cost_per_axis()[k], case["cost_per_axis"], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(batch.cost_integral()[k], case["cost"] * case["inputs"]["T"], rtol=1e-9)


def test_states_thrust_and_body_rates(vectors, batch):
    for k, case in enumerate(vectors["cases"]):
        traj = batch.take(k)
        t = np.array([s["t"] for s in case["samples"]])
        got = {
            "position": traj.position(t)[0], "velocity": traj.velocity(t)[0],
            "acceleration": traj.acceleration(t)[0], "jerk": traj.jerk(t)[0],
        }
        for name, value in got.items():
            ref = np.array([s[name] for s in case["samples"]])
            np.testing.assert_allclose(value, ref, rtol=1e-9, atol=1e-9, err_msg=f"case {case['id']} {name}")
        np.testing.assert_allclose(thrust(traj, t)[0], [s["thrust"] for s in case["samples"]], rtol=0, atol=1e-9)
        ref_w = np.array([s["body_rate_magnitude_analytic"] for s in case["samples"]])
        np.testing.assert_allclose(thrust_direction_rate_norm(traj, t)[0], ref_w, rtol=1e-7, atol=1e-12)


def test_input_feasibility_matches_all_settings_exactly(vectors, batch):
    for setting in vectors["input_settings"]:
        limits = DynamicLimits(setting["fmin"], setting["fmax"], setting["wmax"], setting["minTimeSection"])
        verdicts = input_feasibility(batch, limits)
        for k, case in enumerate(vectors["cases"]):
            ref = next(r for r in case["input_feasibility"] if r["setting"] == setting["setting"])["result"]
            assert InputFeasibility(verdicts[k]).reference_name == ref, (case["id"], setting["setting"])
        # One at a time gives the same answers (no state carried between calls or trajectories).
        for k in range(0, 300, 37):
            assert input_feasibility(batch.take(k), limits)[0] == verdicts[k]


def test_input_feasibility_outcome_counts(vectors, batch):
    counts = {}
    for setting in vectors["input_settings"]:
        limits = DynamicLimits(setting["fmin"], setting["fmax"], setting["wmax"], setting["minTimeSection"])
        for v in input_feasibility(batch, limits):
            name = InputFeasibility(v).reference_name
            counts[name] = counts.get(name, 0) + 1
    assert counts == {"Feasible": 834, "InfeasibleThrustHigh": 240, "InfeasibleThrustLow": 55, "Indeterminable": 71}


def test_feasible_verdicts_respect_the_sampled_extrema(vectors, batch):
    """A different check of soundness: a Feasible verdict never hides a sampled violation."""
    for setting in vectors["input_settings"]:
        limits = DynamicLimits(setting["fmin"], setting["fmax"], setting["wmax"], setting["minTimeSection"])
        verdicts = input_feasibility(batch, limits)
        for k, case in enumerate(vectors["cases"]):
            ex = case["sampled_extrema"]
            if verdicts[k] == InputFeasibility.FEASIBLE:
                assert ex["thrust_min"] >= setting["fmin"] and ex["thrust_max"] <= setting["fmax"]
                assert ex["body_rate_max"] <= setting["wmax"]


def test_plane_verdicts_domain_restricted(vectors, batch):
    for k, case in enumerate(vectors["cases"]):
        traj = batch.take(k)
        for plane in case["position_feasibility"]:
            d = min_plane_distance(traj, [plane["point"]], [plane["normal"]])[0, 0]
            np.testing.assert_allclose(d, plane["min_signed_distance_on_0_T"], atol=1e-9)
            ok = position_feasible(traj, [HalfSpace(tuple(plane["point"]), tuple(plane["normal"]))])[0]
            assert ("Feasible" if ok else "Infeasible") == plane["result_domain_restricted"], case["id"]
