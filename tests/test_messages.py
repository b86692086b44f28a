"""Messages validate themselves on construction and compare exactly."""

from __future__ import annotations

import numpy as np
import pytest

from agent.geometry import se3_exp
from protocol.errors import ProtocolError, ValidationError
from protocol.messages import (
    MESSAGE_TYPES,
    AgentMode,
    AgentStatus,
    FeatureMap,
    GroundTruth,
    HealthFlags,
    MessageKind,
    TrajectoryPlan,
    VioEstimate,
    YawPolicy,
)


def vio(m=4, **over):
    kw = dict(
        agent="a0", seq=1, stamp_ns=10, T_V_B=se3_exp(np.array([1, 2, 3, 0.1, 0.2, 0.3])),
        v_V=np.zeros(3), pose_cov=np.eye(6), health="ok",
        descriptors=np.zeros((m, 32), np.uint8), points_B=np.ones((m, 3)),
        point_cov_B=np.tile(np.eye(3), (m, 1, 1)),
    )
    kw.update(over)
    return VioEstimate(**kw)


def test_valid_message_is_read_only_and_equal_to_itself():
    a = vio()
    assert a == vio() and a.feature_count == 4
    with pytest.raises(ValueError):
        a.points_B[0, 0] = 5.0
    assert a != vio(seq=2)
    assert a != vio(landmark_ids=np.arange(4))


@pytest.mark.parametrize(
    ("over", "field"),
    [
        ({"agent": "Bad"}, "agent"),
        ({"seq": -1}, "seq"),
        ({"seq": 1.0}, "seq"),
        ({"T_V_B": np.diag([1.0, 1.0, -1.0, 1.0])}, "T_V_B"),
        ({"T_V_B": np.eye(4) * 1.001}, "T_V_B"),
        ({"pose_cov": np.ones((6, 6)) + np.triu(np.ones((6, 6)))}, "pose_cov"),
        ({"points_B": np.full((4, 3), np.nan)}, "points_B"),
        ({"points_B": np.ones((5, 3))}, "points_B"),
        ({"descriptors": np.zeros((4, 32), np.float64)}, "descriptors"),
        ({"descriptors": np.zeros((4, 31), np.uint8)}, "descriptors"),
        ({"health": "sick"}, "health"),
        ({"landmark_ids": np.arange(3)}, "landmark_ids"),
        ({"v_V": "abc"}, "v_V"),
    ],
)
def test_invalid_fields_are_named(over, field):
    with pytest.raises(ValidationError) as info:
        vio(**over)
    assert info.value.field == field
    assert isinstance(info.value, ProtocolError)


def test_other_messages_construct():
    FeatureMap(agent="b", seq=0, stamp_ns=0, T_W_B=np.eye(4), pose_cov=np.eye(6),
               descriptors=np.zeros((0, 32), np.uint8), points_B=np.zeros((0, 3)), point_cov_B=np.zeros((0, 3, 3)))
    plan = TrajectoryPlan(agent="b", seq=3, t_start_ns=5, duration_s=1.5, p0=[0, 0, 1], v0=[0, 0, 0], a0=[0, 0, 0],
                          alpha=[1, 2, 3], beta=[0, 0, 0], gamma=[0, 0, 0], yaw_policy="velocity", yaw_rad=0.3)
    assert plan.yaw_policy is YawPolicy.VELOCITY and plan.p0.dtype == np.float64
    with pytest.raises(ValidationError, match="duration_s"):
        TrajectoryPlan(**{**plan.__dict__, "duration_s": 0.0})
    st = AgentStatus(agent="b", seq=0, stamp_ns=1, mode=AgentMode.FLYING, goal_W=[1, 2, 3], p_W=[0, 0, 0],
                     health=int(HealthFlags.VIO_OK | HealthFlags.ARMED), counters={"dropped": 2})
    assert HealthFlags.ARMED in st.health_flags
    with pytest.raises(ValidationError, match="counters"):
        AgentStatus(**{**st.__dict__, "counters": {"x": -1}})
    with pytest.raises(ValidationError, match="agents"):
        GroundTruth(seq=0, stamp_ns=0, agents=("a",), T_W_B=np.tile(np.eye(4), (2, 1, 1)), v_W=np.zeros((2, 3)))
    assert set(MESSAGE_TYPES) == set(MessageKind)
