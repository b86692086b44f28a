"""The simulated VIO's local feature map: landmarks seen within a history window, in the body frame.

For each vehicle and landmark it keeps when the landmark was last seen and the stereo error of
its current *track*. A track starts when a landmark is seen after being out of the window; it
draws a standard-normal triple ``z`` that stays fixed while the track lasts (a VIO refines a
landmark slowly, so its error is strongly correlated from frame to frame). At each sighting
the error is ``J(p_C) diag(s_u, s_v, s_d) z`` in the camera, with ``J`` the Jacobian of stereo
triangulation from ``(u, v, disparity)`` (the same model as
:meth:`agent.camera.CameraConfig.stereo_covariance_C`, so the reported ``point_cov_B`` is the
covariance of that error), and it is stored in W together with its covariance.

The map reported at time t is every landmark seen in ``[t - window, t]`` (at most
``max_features``, most recent first), expressed in the current *true* body frame. That is what
the VIO believes up to its drift: mapping the points through the estimate ``T~_W_B = D T_W_B``
gives ``D p_W``, so a map shows its vehicle's drift while its internal geometry is exact up to
stereo noise. (The drift change within the one-second window is neglected.)

Descriptors: the landmark's fixed 256-bit descriptor with ``descriptor_flip_bits`` random bit
positions flipped per report (a position drawn twice flips back, so "up to" that many); a
``descriptor_confusion`` fraction of the features carries a different, random landmark's
descriptor instead (a matching outlier). ``landmark_ids`` always carry the true landmark.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.camera import CameraConfig
from agent.jit import HAVE_NUMBA
from agent.jit import jit as _jit
from protocol.messages import DESCRIPTOR_BYTES
from sim_world.landmarks import Landmarks
from sim_world.vio import VioConfig
from sim_world.visibility import Visibility

_NEVER_NS = np.iinfo(np.int64).min // 4


def stereo_jacobian_C(camera: CameraConfig, p_C: np.ndarray) -> np.ndarray:
    """``d(x, y, z) / d(u, v, disparity)`` at points ``p_C (..., 3)``: ``(..., 3, 3)``.

    ``z = f_x b / d``, ``x = (u - c_x) z / f_x``, ``y = (v - c_y) z / f_y``, so with
    ``g = dz/dd = -z^2 / (f_x b)``: ``J = [[z/f_x, 0, (x/z) g], [0, z/f_y, (y/z) g], [0, 0, g]]``.
    """
    p_C = np.asarray(p_C, dtype=float)
    x, y, z = p_C[..., 0], p_C[..., 1], p_C[..., 2]
    g = -(z**2) / (camera.fx_px * camera.stereo_baseline_m)
    J = np.zeros((*p_C.shape[:-1], 3, 3))
    J[..., 0, 0] = z / camera.fx_px
    J[..., 1, 1] = z / camera.fy_px
    J[..., 0, 2] = x / z * g
    J[..., 1, 2] = y / z * g
    J[..., 2, 2] = g
    return J


@dataclass(frozen=True, eq=False)
class LocalMap:
    """One vehicle's local map, ready for a :class:`~protocol.messages.VioEstimate`."""

    descriptors: np.ndarray  # (m, 32) uint8
    points_B: np.ndarray  # (m, 3) m
    point_cov_B: np.ndarray  # (m, 3, 3) m^2
    landmark_ids: np.ndarray  # (m,) int64


class LocalFeatureMaps:
    """Local maps of ``n`` vehicles over one landmark set. ``rngs``: one generator per vehicle.

    Storage per (vehicle, landmark), flat over ``n * L``: when it was last seen, where it was
    in the camera then (``p_C``), which frame that was (the camera rotation of each recent frame
    is kept in a ring), and its track's normal triple. Errors and covariances are computed only
    for the features a map actually reports.
    """

    def __init__(self, config: VioConfig, camera: CameraConfig, landmarks: Landmarks,
                 rngs: list[np.random.Generator], *, compiled: bool | None = None):
        self.config = config
        self._compiled = HAVE_NUMBA if compiled is None else compiled
        self.camera = camera
        self.landmarks = landmarks
        self.n = len(rngs)
        self._rngs = list(rngs)
        self.L = L = len(landmarks)
        self.last_seen_ns = np.full(self.n * L, _NEVER_NS, dtype=np.int64)
        self._z = np.zeros((self.n * L, 3))
        self._p_C = np.zeros((self.n * L, 3))
        self._slot = np.zeros(self.n * L, dtype=np.intp)
        self._sigma = np.array([camera.sigma_pixel_px, camera.sigma_pixel_px, camera.sigma_disparity_px])
        self._window_ns = round(config.history_window_s * 1e9)
        self._ring_R = np.zeros((8, self.n, 3, 3))  # camera rotations R_W_C of recent frames
        self._ring_t = np.full(8, _NEVER_NS, dtype=np.int64)
        self._frames = 0

    def observe(self, t_ns: int, vis: Visibility, T_W_C: np.ndarray) -> None:
        """Record the sightings of one frame: ``vis`` from :func:`~sim_world.visibility.visible_landmarks`."""
        slot = self._ring_slot(t_ns)
        self._ring_R[slot] = np.asarray(T_W_C, dtype=float)[:, :3, :3]
        self._ring_t[slot] = t_ns
        if self._compiled:
            self._observe_compiled(t_ns, vis, slot)
            return
        k, j = np.nonzero(vis.visible)
        if k.size == 0:
            return
        f = k * self.L + j
        new = self.last_seen_ns[f] < t_ns - self._window_ns
        if new.any():
            fn = f[new]
            counts = np.bincount(k[new], minlength=self.n)
            z = np.empty((fn.size, 3))
            start = 0
            for i in np.flatnonzero(counts):  # k is sorted: each vehicle's new tracks are contiguous
                z[start:start + counts[i]] = self._rngs[i].standard_normal((counts[i], 3))
                start += counts[i]
            self._z[fn] = z
        self._p_C[f] = vis.p_C[k, j]
        self._slot[f] = slot
        self.last_seen_ns[f] = t_ns

    def _observe_compiled(self, t_ns: int, vis: Visibility, slot: int) -> None:
        """The sightings recorded in two compiled passes (the same values as the numpy path: only
        copies), with the new tracks' normal triples drawn in between, per vehicle, in order."""
        visible = np.ascontiguousarray(vis.visible)
        new_f = np.empty(visible.size, dtype=np.int64)
        counts = np.zeros(self.n, dtype=np.int64)
        n_new = _new_tracks(visible, self.last_seen_ns, t_ns - self._window_ns, new_f, counts)
        if n_new:
            z = np.empty((n_new, 3))
            start = 0
            for i in np.flatnonzero(counts):  # vehicle-major, as the numpy path draws them
                z[start:start + counts[i]] = self._rngs[i].standard_normal((counts[i], 3))
                start += counts[i]
            self._z[new_f[:n_new]] = z
        _record_sightings(visible, np.ascontiguousarray(vis.p_C, dtype=float), slot, t_ns, self.last_seen_ns,
                          self._p_C, self._slot)

    def _ring_slot(self, t_ns: int) -> int:
        """A ring slot for this frame; the ring grows so that no frame in the window is overwritten."""
        slot = self._frames % len(self._ring_t)
        if self._ring_t[slot] >= t_ns - self._window_ns:  # still needed: double the ring
            old = len(self._ring_t)
            self._ring_R = np.concatenate([self._ring_R, np.zeros_like(self._ring_R)])
            self._ring_t = np.concatenate([self._ring_t, np.full(old, _NEVER_NS, dtype=np.int64)])
            # Keep slot numbering consistent: continue in the new half.
            self._frames = old
            slot = old
        self._frames += 1
        return slot

    def in_window(self, i: int, t_ns: int) -> np.ndarray:
        """Indices of the landmarks in vehicle ``i``'s window at ``t_ns``."""
        return np.flatnonzero(self.last_seen_ns[i * self.L:(i + 1) * self.L] >= t_ns - self._window_ns)

    def build(self, i: int, t_ns: int, T_W_B: np.ndarray) -> LocalMap:
        """Vehicle ``i``'s local map at ``t_ns``, in its true body frame ``T_W_B (4, 4)``."""
        cfg = self.config
        rng = self._rngs[i]
        idx = self.in_window(i, t_ns)
        base = i * self.L
        if idx.size > cfg.max_features:
            # Most recently seen first; ties (same frame) in random order.
            order = np.lexsort((rng.random(idx.size), -self.last_seen_ns[base + idx]))
            idx = np.sort(idx[order[: cfg.max_features]])
        f = base + idx
        # Stereo error and covariance of each feature at its last sighting, rotated into W.
        RJ = self._ring_R[self._slot[f], i] @ stereo_jacobian_C(self.camera, self._p_C[f])
        p_W = self.landmarks.positions_W[idx]
        if cfg.point_noise:
            p_W = p_W + np.einsum("mij,mj->mi", RJ, self._sigma * self._z[f])
        T_W_B = np.asarray(T_W_B, dtype=float)
        R_W_B, t_W_B = T_W_B[:3, :3], T_W_B[:3, 3]
        points_B = (p_W - t_W_B) @ R_W_B
        A = R_W_B.T @ RJ  # R_B_C J at the last sighting
        cov_B = (A * self._sigma**2) @ np.swapaxes(A, 1, 2)
        out = LocalMap(self._descriptors(idx, rng), points_B, cov_B, idx.astype(np.int64))
        for arr in (out.descriptors, out.points_B, out.point_cov_B, out.landmark_ids):
            arr.flags.writeable = False  # fresh arrays: a message takes them without a copy
        return out

    def _descriptors(self, idx: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        cfg = self.config
        base = self.landmarks.descriptors
        m = idx.size
        desc = base[idx]  # (fancy indexing copies)
        if cfg.descriptor_confusion > 0 and m and len(base) > 1:
            wrong = rng.random(m) < cfg.descriptor_confusion
            if wrong.any():
                other = rng.integers(0, len(base) - 1, int(wrong.sum()))
                other += other >= idx[wrong]  # any landmark but its own
                desc[wrong] = base[other]
        if cfg.descriptor_flip_bits and m:
            flip_bits(desc, rng.integers(0, 8 * DESCRIPTOR_BYTES, (m, cfg.descriptor_flip_bits)))
        return desc


def _new_tracks(visible, last_seen, threshold, new_f, counts):
    """Flat indices (vehicle-major) of the visible landmarks last seen before ``threshold`` into
    ``new_f``, their number per vehicle into ``counts``; returns how many."""
    n, L = visible.shape
    m = 0
    for i in range(n):
        for j in range(L):
            if visible[i, j] and last_seen[i * L + j] < threshold:
                new_f[m] = i * L + j
                counts[i] += 1
                m += 1
    return m


def _record_sightings(visible, p_C, slot, t_ns, last_seen, store_p_C, store_slot):
    n, L = visible.shape
    for i in range(n):
        for j in range(L):
            if visible[i, j]:
                f = i * L + j
                store_p_C[f, 0], store_p_C[f, 1], store_p_C[f, 2] = p_C[i, j, 0], p_C[i, j, 1], p_C[i, j, 2]
                store_slot[f] = slot
                last_seen[f] = t_ns


if HAVE_NUMBA:
    _new_tracks = _jit()(_new_tracks)
    _record_sightings = _jit()(_record_sightings)


def flip_bits_numpy(desc: np.ndarray, pos: np.ndarray) -> None:
    """Flip bit ``pos[i, k]`` (0-255, LSB first within each byte) of row ``i`` of ``desc (m, 32)``
    uint8, in place, for every k: a position drawn twice flips back."""
    byte, bit = pos >> 3, (1 << (pos & 7)).astype(np.uint8)
    rows = np.arange(len(desc))
    # One flip per row per pass, so no index repeats within a pass and a plain fancy-indexed
    # XOR is exact.
    for k in range(pos.shape[1]):
        desc[rows, byte[:, k]] ^= bit[:, k]


def _flip_bits_kernel(desc, pos):
    for i in range(pos.shape[0]):
        for k in range(pos.shape[1]):
            desc[i, pos[i, k] >> 3] ^= np.uint8(1 << (pos[i, k] & 7))


if HAVE_NUMBA:
    _flip_bits_kernel = _jit()(_flip_bits_kernel)


def flip_bits(desc: np.ndarray, pos: np.ndarray) -> None:
    """:func:`flip_bits_numpy`, compiled when numba is there (XOR is exact: the same bits)."""
    if HAVE_NUMBA:
        _flip_bits_kernel(desc, np.ascontiguousarray(pos, dtype=np.int64))
    else:  # pragma: no cover
        flip_bits_numpy(desc, pos)
