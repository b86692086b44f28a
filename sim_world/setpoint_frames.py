"""Setpoints re-expressed in another frame: what the world does at every control step for a
vehicle commanded in its VIO frame (:meth:`sim_world.world.World.command_vio`).

:class:`SetpointFrameChange` holds a transform ``T_A_B`` with what the mapping needs of it
(rotation, translation, whether it turns about z only, its yaw), so that the world builds it
once per drift change (at camera frames) instead of at every control step, and maps each new
setpoint with a few small products. The mapped setpoint is built without re-running
:class:`~sim_world.vehicle_types.Setpoint`'s checks: its input was checked, and the mapping
makes fresh float arrays of the same shape (see :meth:`Setpoint.from_checked`).
"""

from __future__ import annotations

import numpy as np

from agent.geometry import wrap_angle, yaw_of
from sim_world.vehicle_types import Setpoint

_ZERO = np.zeros(3)
_ZERO.flags.writeable = False


class SetpointFrameChange:
    """Maps setpoints given in frame B to frame A, for one ``T_A_B (4, 4)``.

    NaN entries mean "not commanded" on that axis (PX4's semantics). Between gravity-aligned
    frames (a rotation about z, as between W, V and the drift) the horizontal pair and the
    vertical axis transform separately, so a velocity-controlled descent with a held
    horizontal position stays one; for a general rotation a NaN spreads to the axes it mixes into.
    """

    def __init__(self, T_A_B: np.ndarray):
        T = np.asarray(T_A_B, dtype=float)
        self.R, self.t = T[:3, :3], T[:3, 3]
        self.about_z = abs(self.R[2, 2] - 1.0) < 1e-9
        self._R2, self._t2 = self.R[:2, :2], self.t[:2]  # views, as the products always took them
        self._yaw = yaw_of(self.R)

    def _vec(self, x, offset: np.ndarray):
        if x is None:
            return None
        x = np.asarray(x, dtype=float)
        if not self.about_z:
            return self.R @ x + offset
        out = np.empty(3)
        out[:2] = self._R2 @ x[:2] + offset[:2]  # NaN in x or y: the pair is uncommanded
        out[2] = x[2] + offset[2]  # (+ 0.0 for vectors: keeps the sign rules of the sum, -0.0 -> 0.0)
        return out

    def __call__(self, sp: Setpoint) -> Setpoint:
        """``sp`` (in B) expressed in A."""
        return Setpoint.from_checked(
            p_W=self._vec(sp.p_W, self.t), v_W=self._vec(sp.v_W, _ZERO), a_W=self._vec(sp.a_W, _ZERO),
            yaw_rad=None if sp.yaw_rad is None else float(wrap_angle(sp.yaw_rad + self._yaw)),
            yaw_rate_radps=sp.yaw_rate_radps,
        )


def transform_setpoint(sp: Setpoint, T_A_B: np.ndarray) -> Setpoint:
    """A setpoint given in frame B, expressed in frame A (see :class:`SetpointFrameChange`)."""
    return SetpointFrameChange(T_A_B)(sp)
