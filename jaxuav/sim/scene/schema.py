"""What a scene file may say: the error every bad input raises, the fields of the corridor,
of each obstacle kind (`FieldSpec`) and of a pool, and the `Corridor`, `Obstacle`, `Pool` and
`Scene` that `parse` builds from a file."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

DEFAULT_DRONE_RADIUS = 0.25  # the drone sphere `loads` checks a scene for, and `compile`'s


class SceneError(ValueError):
    """Bad scene input; the message names file, obstacle index and kind, and field."""


class SceneCostWarning(UserWarning):
    """A scene valid but costly: its geometry makes compiling and stepping it unusually slow."""


@dataclass(frozen=True)
class FieldSpec:
    dim: int = 0  # 0 = scalar, else a vector of this length
    default: Any = None  # None = required
    positive: bool = False
    nonneg: bool = False


F = FieldSpec

OBSTACLE_FIELDS: dict[str, dict[str, FieldSpec]] = {
    "cylinder": {"y": F(), "x": F(), "radius": F(positive=True)},
    "inclined_cylinder": {
        "y": F(), "x0": F(), "z0": F(), "x1": F(), "z1": F(), "radius": F(positive=True),
    },
    "beam": {"y": F(), "z": F(), "thickness": F(positive=True), "depth": F(default=0.4, positive=True)},
    "window": {
        "y": F(), "center": F(dim=2), "size": F(dim=2, positive=True), "depth": F(positive=True),
    },
    "s_curve": {
        "y": F(), "length": F(positive=True), "gap": F(positive=True),
        "thickness": F(default=0.2, positive=True),
    },
    "u_channel": {
        "y": F(), "length": F(positive=True), "x": F(), "width": F(positive=True),
        "floor": F(nonneg=True),
    },
    "arch": {
        "y": F(), "width": F(positive=True), "height": F(positive=True),
        "depth": F(positive=True), "x": F(default=0.0),
    },
    "box": {"pos": F(dim=3), "size": F(dim=3, positive=True), "euler": F(dim=3, default=(0.0, 0.0, 0.0))},
    "capsule": {"from": F(dim=3), "to": F(dim=3), "radius": F(positive=True)},
    "sphere": {"pos": F(dim=3), "radius": F(positive=True)},
}

CORRIDOR_FIELDS: dict[str, FieldSpec] = {
    "length": F(positive=True),
    "width": F(positive=True),
    "height": F(positive=True),
    "goal_y": F(positive=True),
    "start": F(dim=3),
    "start_jitter": F(dim=3, default=(0.0, 0.0, 0.0), nonneg=True),
    "back_y": F(default=-2.0),
}


@dataclass(frozen=True)
class Corridor:
    length: float
    width: float
    height: float
    goal_y: float
    start: tuple
    start_jitter: tuple
    back_y: float


POOL_ORDERS = ("shuffle", "file")


@dataclass(frozen=True)
class Pool:
    """A `[pool]` table: each layout draws `count` of the scene's obstacles and lines them up.

    count     (lo, hi) integers, inclusive: how many obstacles a layout holds
    first_y   (lo, hi): the y of the first obstacle's near edge
    gap       (lo, hi): the free y distance from one obstacle's far edge to the next one's near
              edge, drawn anew for each pair
    order     'shuffle' (a uniform random order) or 'file' (the drawn obstacles in file order)
    weights   per obstacle, its weight in the draw without replacement (all 1: each subset of
              a count equally likely)
    """

    count: tuple
    first_y: tuple
    gap: tuple
    order: str
    weights: tuple


@dataclass(frozen=True)
class Obstacle:
    """One obstacle entry. `lo`/`hi` map each field to its range (equal for fixed values)."""

    index: int
    kind: str
    lo: dict
    hi: dict

    @property
    def is_random(self) -> bool:
        return any(not np.array_equal(self.lo[k], self.hi[k]) for k in self.lo)

    def nominal(self) -> dict:
        return {k: 0.5 * (self.lo[k] + self.hi[k]) for k in self.lo}


@dataclass(frozen=True)
class Scene:
    path: str
    name: str
    corridor: Corridor
    obstacles: tuple
    checked_radius: float | None = None  # the drone radius `loads` checked the scene for
    pool: Pool | None = None  # the [pool] table: the obstacles are then the pool drawn from

    @property
    def is_family(self) -> bool:
        return self.pool is not None or any(o.is_random for o in self.obstacles)

    @property
    def max_obstacles(self) -> int:
        """The most obstacles a layout holds: every one of the file, or a pool's count at its high end."""
        return len(self.obstacles) if self.pool is None else self.pool.count[1]
