"""Worlds as data: TOML files under ``sim_world/worlds/`` loaded into frozen specs, then built.

A :class:`WorldSpec` lists a world's bounds, obstacles (boxes, cylinders, a procedural terrain,
procedurally scattered rocks and trees), textured surfaces and agent placements.
:func:`build_environment` turns it into an :class:`Environment`: the :class:`~sim_world.scene.Scene`,
the sampled :class:`~sim_world.landmarks.Landmarks` and the start/goal placements.

Reproducibility: everything random is drawn from generators seeded by the world's ``seed``
(terrain and scatter from one stream, landmarks from another, generated placements from a
third), so a world is the same on every machine. ``landmark_seed`` re-draws only the landmarks
(an evaluation may vary them across runs while the geometry stays fixed).

Placements: start ``(x, y, h, yaw)`` and goal ``(x, y, h)`` give heights ``h`` *above the
ground* (so they also work on terrain). The spec lists two defaults; agents beyond those are
generated in the start/goal regions, one at a time with a fixed stream, so agent k's placement
does not depend on how many agents there are. Generated placements keep ``min_separation_m``
from each other and ``obstacle_clearance_m`` from obstacles; generated starts face their goal.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from protocol.config import load_config, require
from protocol.errors import ConfigError
from sim_world.landmarks import Landmarks, Texture, sample_landmarks
from sim_world.scene import Box, Cylinder, HeightField, Scene

WORLDS_DIR = Path(__file__).resolve().parent / "worlds"
WORLD_NAMES = ("room", "hallway", "outdoor", "sparse", "wall")

Vec3 = tuple[float, float, float]
Vec2 = tuple[float, float]


class ScatterKind(enum.Enum):
    """What a scatter section places: tilted boxes or vertical cylinders."""

    ROCK = "rock"
    TREE = "tree"


@dataclass(frozen=True)
class BoxSpec:
    """A box (see :class:`sim_world.scene.Box`)."""

    name: str
    center_m: Vec3
    size_m: Vec3
    rpy_rad: Vec3 = (0.0, 0.0, 0.0)
    inverted: bool = False
    ground: bool = False

    def __post_init__(self) -> None:
        require(all(s > 0 for s in self.size_m), "size_m", "must be positive")


@dataclass(frozen=True)
class CylinderSpec:
    """A vertical cylinder (see :class:`sim_world.scene.Cylinder`)."""

    name: str
    center_xy_m: Vec2
    radius_m: float
    z_max_m: float
    z_min_m: float = 0.0
    ground: bool = False

    def __post_init__(self) -> None:
        require(self.radius_m > 0, "radius_m", "must be positive")
        require(self.z_max_m > self.z_min_m, "z_max_m", "must exceed z_min_m")


@dataclass(frozen=True)
class TerrainSpec:
    """A procedural height field: ``base_m`` plus ``n_waves`` sinusoids of random direction and
    phase with wavelengths in ``[wavelength_min_m, wavelength_max_m]``, scaled so that the
    peak-to-peak relief is ``2 * amplitude_m``."""

    origin_xy_m: Vec2
    size_xy_m: Vec2
    cell_m: float = 0.5
    base_m: float = 0.0
    amplitude_m: float = 0.5
    wavelength_min_m: float = 5.0
    wavelength_max_m: float = 20.0
    n_waves: int = 6
    name: str = "terrain"

    def __post_init__(self) -> None:
        require(self.cell_m > 0, "cell_m", "must be positive")
        require(all(s >= 2 * self.cell_m for s in self.size_xy_m), "size_xy_m", "must span at least two cells")
        require(self.amplitude_m >= 0, "amplitude_m", "must be non-negative")
        require(0 < self.wavelength_min_m <= self.wavelength_max_m, "wavelength_max_m",
                "must be >= wavelength_min_m > 0")
        require(self.n_waves >= 1, "n_waves", "must be at least 1")


@dataclass(frozen=True)
class ScatterSpec:
    """``count`` rocks (boxes, random yaw and a small tilt, sunk a little into the ground) or
    trees (cylinders) in a rectangle, at least ``min_spacing_m`` apart (centre to centre) and
    ``clear_radius_m`` from every default start and goal. Each is textured at
    ``texture_density_per_m2``."""

    kind: ScatterKind
    count: int
    region_min_xy_m: Vec2
    region_max_xy_m: Vec2
    name_prefix: str = ""
    min_spacing_m: float = 2.0
    clear_radius_m: float = 2.0
    size_min_m: Vec3 = (0.4, 0.4, 0.3)  # rocks: edge lengths
    size_max_m: Vec3 = (1.5, 1.5, 1.0)
    max_tilt_rad: float = 0.3
    radius_min_m: float = 0.15  # trees
    radius_max_m: float = 0.35
    height_min_m: float = 3.0
    height_max_m: float = 6.0
    texture_density_per_m2: float = 10.0

    def __post_init__(self) -> None:
        require(self.count >= 0, "count", "must be non-negative")
        require(all(a < b for a, b in zip(self.region_min_xy_m, self.region_max_xy_m, strict=True)),
                "region_max_xy_m", "must exceed region_min_xy_m")
        require(all(0 < a <= b for a, b in zip(self.size_min_m, self.size_max_m, strict=True)), "size_max_m",
                "must be >= size_min_m > 0")
        require(0 < self.radius_min_m <= self.radius_max_m, "radius_max_m", "must be >= radius_min_m > 0")
        require(0 < self.height_min_m <= self.height_max_m, "height_max_m", "must be >= height_min_m > 0")


@dataclass(frozen=True)
class AgentsSpec:
    """Default placements and where to generate more (see the module docstring)."""

    starts: tuple[tuple[float, float, float, float], ...]
    goals: tuple[Vec3, ...]
    start_region_min_xy_m: Vec2
    start_region_max_xy_m: Vec2
    goal_region_min_xy_m: Vec2
    goal_region_max_xy_m: Vec2
    flight_height_m: float = 1.2
    min_separation_m: float = 1.0
    obstacle_clearance_m: float = 0.8

    def __post_init__(self) -> None:
        require(len(self.starts) >= 2, "starts", "list at least the two default starts")
        require(len(self.goals) == len(self.starts), "goals", "one goal per default start")
        require(self.flight_height_m > 0, "flight_height_m", "must be positive")
        require(self.min_separation_m > 0, "min_separation_m", "must be positive")


@dataclass(frozen=True)
class WorldSpec:
    """A world: bounds (the flight volume), obstacles, textures and agent placements."""

    name: str
    bounds_min_m: Vec3
    bounds_max_m: Vec3
    agents: AgentsSpec
    description: str = ""
    seed: int = 0
    ground_default_z_m: float = 0.0
    boxes: tuple[BoxSpec, ...] = ()
    cylinders: tuple[CylinderSpec, ...] = ()
    terrain: TerrainSpec | None = None
    scatter: tuple[ScatterSpec, ...] = ()
    textures: tuple[Texture, ...] = ()

    def __post_init__(self) -> None:
        require(all(a < b for a, b in zip(self.bounds_min_m, self.bounds_max_m, strict=True)), "bounds_max_m",
                "must exceed bounds_min_m on every axis")
        names = [b.name for b in self.boxes] + [c.name for c in self.cylinders]
        if self.terrain is not None:
            names.append(self.terrain.name)
        dup = sorted({n for n in names if names.count(n) > 1})
        require(not dup, "boxes", f"duplicate primitive name {dup[:1]}")


def world_path(name: str) -> Path:
    return WORLDS_DIR / f"{name}.toml"


def load_world(name_or_path: str | Path) -> WorldSpec:
    """Load a world by name (``room``, ...) or from a TOML file path."""
    p = Path(name_or_path)
    if p.suffix != ".toml":
        if str(name_or_path) not in WORLD_NAMES and not world_path(str(name_or_path)).exists():
            raise ConfigError("world", f"{name_or_path!r} is not a world (known: {', '.join(WORLD_NAMES)})")
        p = world_path(str(name_or_path))
    return load_config(WorldSpec, p)


@dataclass(frozen=True, eq=False)
class Environment:
    """A built world: scene, landmarks and placements."""

    spec: WorldSpec
    scene: Scene
    landmarks: Landmarks

    @property
    def name(self) -> str:
        return self.spec.name

    def ground_height(self, xy: np.ndarray) -> np.ndarray:
        """Ground height (m) under ``(n, 2)`` points (floor, enclosure floor or terrain)."""
        return self.scene.ground_height(xy, self.spec.ground_default_z_m)

    def starts(self, n: int) -> np.ndarray:
        """``(n, 4)`` start placements ``[x, y, z, yaw]`` with z absolute (ground + height)."""
        return self._placements(n)[0]

    def goals(self, n: int) -> np.ndarray:
        """``(n, 3)`` goal positions in W, z absolute."""
        return self._placements(n)[1]

    def _placements(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        require(n >= 1, "agents", "need at least one agent")
        have = self._generated
        while len(have[0]) < n:
            self._generate_one(have)
        return np.array(have[0][:n]), np.array(have[1][:n])

    @cached_property
    def _generated(self) -> tuple[list, list, np.random.Generator]:
        a = self.spec.agents
        starts, goals = [], []
        for (x, y, h, yaw), (gx, gy, gh) in zip(a.starts, a.goals, strict=True):
            starts.append(np.array([x, y, self._ground1(x, y) + h, yaw]))
            goals.append(np.array([gx, gy, self._ground1(gx, gy) + gh]))
        return starts, goals, np.random.default_rng([self.spec.seed, 3])

    def _ground1(self, x: float, y: float) -> float:
        return float(self.ground_height(np.array([[x, y]]))[0])

    def _generate_one(self, have) -> None:
        a = self.spec.agents
        starts, goals, rng = have
        start = self._free_point(rng, a.start_region_min_xy_m, a.start_region_max_xy_m, [s[:3] for s in starts])
        goal = self._free_point(rng, a.goal_region_min_xy_m, a.goal_region_max_xy_m, list(goals))
        yaw = math.atan2(goal[1] - start[1], goal[0] - start[0])
        starts.append(np.array([*start, yaw]))
        goals.append(goal)

    def _free_point(self, rng, lo, hi, taken) -> np.ndarray:
        a = self.spec.agents
        for _ in range(20000):
            x, y = rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1])
            p = np.array([x, y, self._ground1(x, y) + a.flight_height_m])
            if taken and min(np.linalg.norm(p - np.asarray(q)) for q in taken) < a.min_separation_m:
                continue
            if self.scene.signed_distance(p[None])[0] < a.obstacle_clearance_m:
                continue
            return p
        raise ConfigError("agents", f"no room for agent {len(taken)} in world {self.name!r}: enlarge the "
                                    f"start/goal regions or lower min_separation_m ({a.min_separation_m})")


def build_environment(spec: WorldSpec, *, landmark_seed: int | None = None, landmark_count: int | None = None,
                      density_scale: float = 1.0) -> Environment:
    """Build the scene, sample the landmarks (optionally exactly ``landmark_count``)."""
    require(density_scale >= 0, "density_scale", "must be non-negative")
    content_rng = np.random.default_rng([spec.seed, 1])
    boxes = [Box(b.name, b.center_m, b.size_m, b.rpy_rad, b.inverted, b.ground) for b in spec.boxes]
    cylinders = [Cylinder(c.name, c.center_xy_m, c.radius_m, c.z_min_m, c.z_max_m, c.ground) for c in spec.cylinders]
    terrain = _terrain(spec.terrain, content_rng) if spec.terrain is not None else None
    textures = list(spec.textures)
    base = Scene(boxes, cylinders, terrain)
    keep_clear = [(x, y) for x, y, _, _ in spec.agents.starts] + [(x, y) for x, y, _ in spec.agents.goals]
    for i, sc in enumerate(spec.scatter):
        new_boxes, new_cyls = _scatter(sc, i, content_rng, base, spec.ground_default_z_m, keep_clear,
                                       [b.center_m[:2] for b in boxes] + [c.center_xy_m for c in cylinders])
        boxes += new_boxes
        cylinders += new_cyls
        textures += [Texture(o.name, sc.texture_density_per_m2) for o in (*new_boxes, *new_cyls)]
    scene = Scene(boxes, cylinders, terrain)
    if density_scale != 1.0:
        textures = [replace(t, density_per_m2=t.density_per_m2 * density_scale) for t in textures]
    lm_rng = np.random.default_rng([spec.seed if landmark_seed is None else landmark_seed, 2])
    try:
        landmarks = sample_landmarks(scene, textures, lm_rng, count=landmark_count)
    except ValueError as err:
        raise ConfigError("textures", str(err)) from None
    return Environment(spec, scene, landmarks)


def load_environment(name_or_path: str | Path, **kwargs) -> Environment:
    """:func:`load_world` then :func:`build_environment`."""
    return build_environment(load_world(name_or_path), **kwargs)


def _terrain(t: TerrainSpec, rng: np.random.Generator) -> HeightField:
    nx = round(t.size_xy_m[0] / t.cell_m) + 1
    ny = round(t.size_xy_m[1] / t.cell_m) + 1
    x = t.origin_xy_m[0] + t.cell_m * np.arange(nx)
    y = t.origin_xy_m[1] + t.cell_m * np.arange(ny)
    X, Y = np.meshgrid(x, y)
    z = np.zeros_like(X)
    for _ in range(t.n_waves):
        ang = rng.uniform(0, 2 * math.pi)
        lam = rng.uniform(t.wavelength_min_m, t.wavelength_max_m)
        k = 2 * math.pi / lam
        z += rng.uniform(0.5, 1.0) * np.sin(k * (math.cos(ang) * X + math.sin(ang) * Y) + rng.uniform(0, 2 * math.pi))
    span = z.max() - z.min()
    z = (z - 0.5 * (z.max() + z.min())) * (2 * t.amplitude_m / span if span > 0 else 0.0) + t.base_m
    return HeightField(t.name, t.origin_xy_m, t.cell_m, z, ground=True)


def _scatter(sc: ScatterSpec, index: int, rng, base: Scene, ground_default: float, keep_clear, taken_xy):
    prefix = sc.name_prefix or f"{sc.kind.value}{index}_"
    placed: list[tuple[float, float]] = list(taken_xy)
    boxes, cyls = [], []
    attempts = 0
    while len(boxes) + len(cyls) < sc.count:
        attempts += 1
        if attempts > 200 * max(sc.count, 1):
            raise ConfigError("scatter", f"could not place {sc.count} {sc.kind.value}s "
                                         f"{sc.min_spacing_m} m apart in the region")
        x = rng.uniform(sc.region_min_xy_m[0], sc.region_max_xy_m[0])
        y = rng.uniform(sc.region_min_xy_m[1], sc.region_max_xy_m[1])
        if any(math.hypot(x - a, y - b) < sc.min_spacing_m for a, b in placed):
            continue
        if any(math.hypot(x - a, y - b) < sc.clear_radius_m for a, b in keep_clear):
            continue
        z0 = float(base.ground_height(np.array([[x, y]]), ground_default)[0])
        name = f"{prefix}{len(boxes) + len(cyls)}"
        if sc.kind is ScatterKind.ROCK:
            size = tuple(float(v) for v in rng.uniform(sc.size_min_m, sc.size_max_m))
            rpy = (float(rng.uniform(-sc.max_tilt_rad, sc.max_tilt_rad)),
                   float(rng.uniform(-sc.max_tilt_rad, sc.max_tilt_rad)), float(rng.uniform(0, 2 * math.pi)))
            # Sunk by a fifth of its height so that the tilted box sits in the ground, not on a corner.
            boxes.append(Box(name, (x, y, z0 + 0.3 * size[2]), size, rpy))
        else:
            r = float(rng.uniform(sc.radius_min_m, sc.radius_max_m))
            h = float(rng.uniform(sc.height_min_m, sc.height_max_m))
            cyls.append(Cylinder(name, (x, y), r, z0 - 0.5, z0 + h))
        placed.append((x, y))
    return boxes, cyls
