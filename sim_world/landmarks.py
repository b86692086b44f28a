"""Landmarks: points sampled uniformly on textured surfaces, each with a fixed 256-bit descriptor.

A :class:`Texture` names a primitive of the scene, which of its surfaces carry features, a
density (landmarks per square metre) and optionally a clip region (an axis-aligned box in W
outside of which the surface is featureless). Sampling is a Poisson process of that density
on each surface patch (so the count on a patch is Poisson with mean density x area and the
points are uniform on it); points that would lie inside or on the far side of another solid
(a floor under a block) are discarded. ``count`` forces an exact total by scaling all
densities and subsampling, for benchmarks that need a fixed landmark count.

Box faces are named in the box's own frame: ``+x -x +y -y +z -z``; an enclosure's faces are its
inner walls (``-z`` is the floor, ``+z`` the ceiling). Cylinders have ``side`` and ``top``.
A height field has one surface, sampled uniformly by area (rejection on the slope factor).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.config import require
from protocol.messages import DESCRIPTOR_BYTES
from sim_world.scene import Scene

BOX_FACES = ("+x", "-x", "+y", "-y", "+z", "-z")
CYLINDER_SURFACES = ("side", "top")
_CLEARANCE_PROBE_M = 1e-4  # how far off its surface a landmark must be in free space


@dataclass(frozen=True)
class Texture:
    """Features on (some surfaces of) one primitive. Empty ``faces`` means all of them.

    ``region_min_m``/``region_max_m`` clip the texture to a box in W. ``stripe_axis`` ("x", "y"
    or "z", in W) with ``stripe_period_m`` and ``stripe_width_m`` keeps only the bands where
    ``(coordinate - offset) mod period < width``: structured features (panels, shelves, door frames).
    """

    surface: str
    density_per_m2: float
    faces: tuple[str, ...] = ()
    region_min_m: tuple[float, float, float] | None = None
    region_max_m: tuple[float, float, float] | None = None
    stripe_axis: str | None = None
    stripe_period_m: float = 1.0
    stripe_width_m: float = 0.5
    stripe_offset_m: float = 0.0

    def __post_init__(self) -> None:
        require(self.density_per_m2 >= 0, "density_per_m2", "must be non-negative")
        known = BOX_FACES + CYLINDER_SURFACES
        bad = [f for f in self.faces if f not in known]
        require(not bad, "faces", f"unknown face {bad[:1]} (known: {', '.join(known)})")
        require((self.region_min_m is None) == (self.region_max_m is None), "region_min_m",
                "give both region_min_m and region_max_m, or neither")
        if self.region_min_m is not None:
            require(all(a < b for a, b in zip(self.region_min_m, self.region_max_m, strict=True)),
                    "region_max_m", "must exceed region_min_m on every axis")
        require(self.stripe_axis in (None, "x", "y", "z"), "stripe_axis", "must be x, y or z")
        require(self.stripe_period_m > 0, "stripe_period_m", "must be positive")
        require(0 < self.stripe_width_m <= self.stripe_period_m, "stripe_width_m", "must be in (0, period]")

    def keeps(self, p_W: np.ndarray) -> np.ndarray:
        """Which of the ``(n, 3)`` surface points the clip region and stripes keep."""
        keep = np.ones(len(p_W), dtype=bool)
        if self.region_min_m is not None:
            keep &= np.all((p_W >= self.region_min_m) & (p_W <= self.region_max_m), axis=1)
        if self.stripe_axis is not None:
            c = p_W[:, "xyz".index(self.stripe_axis)]
            keep &= np.mod(c - self.stripe_offset_m, self.stripe_period_m) < self.stripe_width_m
        return keep


@dataclass(frozen=True, eq=False)
class Landmarks:
    """``positions_W (L, 3)`` m, unit ``normals_W (L, 3)`` (into free space), ``primitive (L,)``
    index in the scene, ``descriptors (L, 32) uint8`` (256 bits, fixed per landmark)."""

    positions_W: np.ndarray
    normals_W: np.ndarray
    primitive: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return int(self.positions_W.shape[0])

    def subset(self, index) -> Landmarks:
        return Landmarks(self.positions_W[index], self.normals_W[index], self.primitive[index],
                         self.descriptors[index])


@dataclass(frozen=True)
class _Patch:
    """A sampleable surface: ``kind`` in {"rect", "side", "disk", "terrain"} and its geometry."""

    kind: str
    primitive: int
    area_m2: float
    density: float
    center: np.ndarray
    axis_u: np.ndarray | None = None  # rect: unit in-plane axes with half lengths
    axis_v: np.ndarray | None = None
    half_u: float = 0.0
    half_v: float = 0.0
    normal: np.ndarray | None = None
    radius: float = 0.0
    z_min: float = 0.0
    z_max: float = 0.0


def sample_landmarks(scene: Scene, textures, rng: np.random.Generator, count: int | None = None) -> Landmarks:
    """Sample landmarks on the textured surfaces of ``scene`` (see the module docstring)."""
    textures = tuple(textures)
    patches = [(p, t) for t in textures for p in _patches(scene, t)]
    if count is None:
        return _sample(scene, patches, rng, 1.0)
    require(count >= 0, "count", "must be non-negative")
    if count == 0 or not patches:
        return _empty()
    # A pilot pass gives the yield after clipping; then oversample and thin to the exact count.
    pilot = _sample(scene, patches, rng, 1.0)
    scale = 1.3 * count / max(len(pilot), 1)
    dense = _sample(scene, patches, rng, scale)
    for _ in range(8):
        if len(dense) >= count:
            break
        scale *= 2.0
        dense = _sample(scene, patches, rng, scale)
    if len(dense) < count:
        raise ValueError(f"could not place {count} landmarks on the textured surfaces (got {len(dense)})")
    keep = np.sort(rng.choice(len(dense), size=count, replace=False))
    return dense.subset(keep)


def _empty() -> Landmarks:
    return Landmarks(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, dtype=np.intp),
                     np.zeros((0, DESCRIPTOR_BYTES), dtype=np.uint8))


def _sample(scene: Scene, patches, rng: np.random.Generator, scale: float) -> Landmarks:
    pos, nrm, prim = [], [], []
    for patch, tex in patches:
        n = int(rng.poisson(patch.density * scale * patch.area_m2))
        if n == 0:
            continue
        p, nv = _sample_patch(scene, patch, n, rng)
        keep = tex.keeps(p)
        p, nv = p[keep], nv[keep]
        pos.append(p)
        nrm.append(nv)
        prim.append(np.full(len(p), patch.primitive, dtype=np.intp))
    if not pos:
        return _empty()
    pos, nrm, prim = np.concatenate(pos), np.concatenate(nrm), np.concatenate(prim)
    # Drop points covered by another solid (probe just off the surface, into free space).
    free = scene.signed_distance(pos + _CLEARANCE_PROBE_M * nrm, include_ground=True) > 0.5 * _CLEARANCE_PROBE_M
    pos, nrm, prim = pos[free], nrm[free], prim[free]
    desc = rng.integers(0, 256, size=(len(pos), DESCRIPTOR_BYTES), dtype=np.uint8)
    return Landmarks(pos, nrm, prim, desc)


def _sample_patch(scene: Scene, patch: _Patch, n: int, rng: np.random.Generator):
    if patch.kind == "rect":
        uv = rng.uniform(-1.0, 1.0, size=(n, 2))
        p = patch.center + uv[:, :1] * patch.half_u * patch.axis_u + uv[:, 1:] * patch.half_v * patch.axis_v
        return p, np.broadcast_to(patch.normal, (n, 3)).copy()
    if patch.kind == "side":
        ang = rng.uniform(0.0, 2 * math.pi, n)
        radial = np.stack([np.cos(ang), np.sin(ang), np.zeros(n)], axis=1)
        z = rng.uniform(patch.z_min, patch.z_max, n)
        p = np.column_stack([patch.center[0] + patch.radius * radial[:, 0],
                             patch.center[1] + patch.radius * radial[:, 1], z])
        return p, radial
    if patch.kind == "disk":
        r = patch.radius * np.sqrt(rng.uniform(0.0, 1.0, n))
        ang = rng.uniform(0.0, 2 * math.pi, n)
        p = np.column_stack([patch.center[0] + r * np.cos(ang), patch.center[1] + r * np.sin(ang),
                             np.full(n, patch.z_max)])
        return p, np.broadcast_to([0.0, 0.0, 1.0], (n, 3)).copy()
    if patch.kind == "terrain":
        hf = scene.heightfield
        x0, x1, y0, y1 = hf.extent_xy_m
        out = []
        bound = math.sqrt(1.0 + hf.lipschitz**2)
        need = n
        while need > 0:  # uniform by area: accept with probability sqrt(1 + |grad h|^2) / bound
            xy = np.column_stack([rng.uniform(x0, x1, 2 * need), rng.uniform(y0, y1, 2 * need)])
            g = _terrain_gradient(hf, xy)
            weight = np.sqrt(1.0 + (g**2).sum(axis=1)) / bound
            xy = xy[rng.uniform(0.0, 1.0, len(xy)) < weight][:need]
            out.append(xy)
            need -= len(xy)
        xy = np.concatenate(out)
        g = _terrain_gradient(hf, xy)
        normal = np.column_stack([-g[:, 0], -g[:, 1], np.ones(len(xy))])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        return np.column_stack([xy, hf.height(xy)]), normal
    raise AssertionError(patch.kind)


def _terrain_gradient(hf, xy: np.ndarray) -> np.ndarray:
    e = 1e-4 * hf.cell_m
    ex, ey = np.array([e, 0.0]), np.array([0.0, e])
    dx = (hf.height(xy + ex) - hf.height(xy - ex)) / (2 * e)
    dy = (hf.height(xy + ey) - hf.height(xy - ey)) / (2 * e)
    return np.column_stack([dx, dy])


def surface_area(scene: Scene, texture: Texture) -> float:
    """Total area (m^2) of the surfaces a texture covers, before clipping."""
    return float(sum(p.area_m2 for p in _patches(scene, texture)))


def _patches(scene: Scene, tex: Texture) -> list[_Patch]:
    try:
        k = scene.names.index(tex.surface)
    except ValueError:
        raise ValueError(f"texture surface {tex.surface!r} is not a primitive of the scene") from None
    rho = tex.density_per_m2
    if k < scene.n_boxes:
        box = scene.boxes[k]
        R, h, c = scene.box_R[k], scene.box_h[k], scene.box_c[k]
        out = []
        for axis in range(3):
            for sign, label in ((1.0, "+"), (-1.0, "-")):
                name = f"{label}{'xyz'[axis]}"
                if tex.faces and name not in tex.faces:
                    continue
                u_ax, v_ax = [a for a in range(3) if a != axis]
                n_out = sign * R[:, axis]
                out.append(_Patch(
                    "rect", k, 4.0 * h[u_ax] * h[v_ax], rho, c + sign * h[axis] * R[:, axis],
                    axis_u=R[:, u_ax], axis_v=R[:, v_ax], half_u=float(h[u_ax]), half_v=float(h[v_ax]),
                    normal=-n_out if box.inverted else n_out))
        return out
    if k < scene.n_boxes + scene.n_cylinders:
        cyl = scene.cylinders[k - scene.n_boxes]
        center = np.array([*cyl.center_xy_m, 0.0])
        out = []
        if not tex.faces or "side" in tex.faces:
            out.append(_Patch("side", k, 2 * math.pi * cyl.radius_m * (cyl.z_max_m - cyl.z_min_m), rho, center,
                              radius=cyl.radius_m, z_min=cyl.z_min_m, z_max=cyl.z_max_m))
        if not tex.faces or "top" in tex.faces:
            out.append(_Patch("disk", k, math.pi * cyl.radius_m**2, rho, center, radius=cyl.radius_m,
                              z_max=cyl.z_max_m))
        return out
    hf = scene.heightfield
    x0, x1, y0, y1 = hf.extent_xy_m
    # Area of the terrain by midpoint quadrature of the slope factor on the grid cells.
    gx = np.linspace(x0, x1, 4 * hf.heights_m.shape[1] + 1)
    gy = np.linspace(y0, y1, 4 * hf.heights_m.shape[0] + 1)
    mx, my = np.meshgrid(0.5 * (gx[1:] + gx[:-1]), 0.5 * (gy[1:] + gy[:-1]))
    g = _terrain_gradient(hf, np.column_stack([mx.ravel(), my.ravel()]))
    area = float(np.sqrt(1.0 + (g**2).sum(axis=1)).mean() * (x1 - x0) * (y1 - y0))
    return [_Patch("terrain", k, area, rho, np.zeros(3))]
