"""Corridor worlds: TOML scene file -> validated `Scene` -> compiled `World`.

    load(path)  -> Scene      parse and validate; every error is a SceneError naming the
                              file, the obstacle (index, kind) and the field
    compile(scene) -> World   MjModel + mjx.Model + layout arrays + metadata

Frame: x right, y forward along the corridor, z up; metres, radians. The corridor is
x in [-width/2, width/2], z in [0, height], y from `back_y` (a back wall, default -2) to
`length`; floor, ceiling, side walls and back wall are infinite planes (cheapest for rays and
distances; the open far end lies beyond the out-of-bounds limit).

Layout is data, not code. Every obstacle kind expands to a fixed list of MJX-supported
primitives (planes, boxes, capsules, spheres; never CYLINDER, which `mjx.put_model` rejects
against spheres/boxes and `mjx.ray` ignores), so one compiled World has a fixed set of geom
slots. Their positions, orientations and sizes form a `Layout` pytree computed by a pure
function of the obstacle fields; a field written as `{ uniform = [lo, hi] }` is drawn by
`World.sample_layout(key)`, so `jax.vmap` over keys gives N different corridors in one
batch, and `World.model_for(layout)` puts a layout into the mjx.Model.

Geom order in the model: the static world geoms (layout slots 0..G-1: the 5 planes, then each
obstacle's primitives in file order), then the drone's sphere (geom G, body 1).
"""

from __future__ import annotations

import argparse
import math
import pathlib
import re
import sys
import tomllib
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from jaxuav import geometry as G
from jaxuav.quadrotor import Airframe

EPS_SIZE = 1e-3  # a box slot whose nominal extent vanishes (opening against a wall) keeps 1 mm
ARCH_SLICES = 4  # horizontal slabs approximating each side of the arch's half-disc
WALL_OVERLAP = 0.05  # obstacles reach this far into the side walls so no ray slips between


class SceneError(ValueError):
    """Bad scene input; the message names file, obstacle index and kind, and field."""


# ----------------------------------------------------------------------------- schema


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

    @property
    def is_family(self) -> bool:
        return any(o.is_random for o in self.obstacles)


# ----------------------------------------------------------------------------- parsing


def _where(path, obstacle=None, field=None) -> str:
    """`path: obstacle[i] (kind): field 'f'`; `obstacle` is (index, kind), or a table's name."""
    s = str(path)
    if isinstance(obstacle, str):
        s += f": {obstacle}"
    elif obstacle is not None:
        s += f": obstacle[{obstacle[0]}] ({obstacle[1]})"
    if field is not None:
        s += f": field '{field}'"
    return s


def _number(path, where_o, name, value, what="a number") -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SceneError(f"{_where(path, where_o, name)}: expected {what}, got {value!r}")
    try:
        finite = math.isfinite(value)
    except OverflowError:  # an integer beyond any float
        raise SceneError(f"{_where(path, where_o, name)}: expected a finite number, got an integer of "
                         f"{len(str(abs(value)))} digits") from None
    if not finite:
        raise SceneError(f"{_where(path, where_o, name)}: expected a finite number, got {value!r}")
    return float(value)


def _range_or_number(path, where_o, name, value, allow_range) -> tuple[float, float]:
    if isinstance(value, dict):
        if not allow_range:
            raise SceneError(
                f"{_where(path, where_o, name)}: ranges are allowed only in obstacle fields, got {value!r}"
            )
        if set(value) != {"uniform"}:
            raise SceneError(
                f"{_where(path, where_o, name)}: expected a number or {{ uniform = [lo, hi] }}, got {value!r}"
            )
        r = value["uniform"]
        if not isinstance(r, list) or len(r) != 2:
            raise SceneError(f"{_where(path, where_o, name)}: uniform needs [lo, hi], got {r!r}")
        lo = _number(path, where_o, name, r[0])
        hi = _number(path, where_o, name, r[1])
        if lo > hi:
            raise SceneError(f"{_where(path, where_o, name)}: uniform range has lo > hi: [{lo}, {hi}]")
        return lo, hi
    v = _number(path, where_o, name, value)
    return v, v


def _parse_field(path, where_o, name, spec: FieldSpec, value, allow_range) -> tuple[np.ndarray, np.ndarray]:
    if spec.dim == 0:
        lo, hi = _range_or_number(path, where_o, name, value, allow_range)
        lo, hi = np.array(lo), np.array(hi)
    else:
        if isinstance(value, dict) and allow_range and set(value) == {"uniform"}:
            r = value["uniform"]
            ok = (
                isinstance(r, list) and len(r) == 2
                and all(isinstance(x, list) and len(x) == spec.dim for x in r)
            )
            if not ok:
                raise SceneError(
                    f"{_where(path, where_o, name)}: vector uniform needs [[lo x{spec.dim}], [hi x{spec.dim}]], got {r!r}"
                )
            lo = np.array([_number(path, where_o, name, x) for x in r[0]])
            hi = np.array([_number(path, where_o, name, x) for x in r[1]])
            if np.any(lo > hi):
                raise SceneError(f"{_where(path, where_o, name)}: uniform range has lo > hi: {r!r}")
        elif isinstance(value, (list, tuple)) and len(value) == spec.dim:
            pairs = [_range_or_number(path, where_o, name, x, allow_range) for x in value]
            lo = np.array([p[0] for p in pairs])
            hi = np.array([p[1] for p in pairs])
        else:
            raise SceneError(
                f"{_where(path, where_o, name)}: expected a list of {spec.dim} numbers, got {value!r}"
            )
    if spec.positive and np.any(lo <= 0):
        raise SceneError(f"{_where(path, where_o, name)}: must be > 0, got {value!r}")
    if spec.nonneg and np.any(lo < 0):
        raise SceneError(f"{_where(path, where_o, name)}: must be >= 0, got {value!r}")
    return lo, hi


def _parse_table(path, where_o, table: dict, specs: dict, allow_range: bool, skip=()) -> tuple[dict, dict]:
    extra = sorted(set(table) - set(specs) - set(skip))
    if extra:
        raise SceneError(
            f"{_where(path, where_o, extra[0])}: unknown field (allowed: {', '.join(specs)})"
        )
    lo, hi = {}, {}
    for name, spec in specs.items():
        if name in table:
            lo[name], hi[name] = _parse_field(path, where_o, name, spec, table[name], allow_range)
        elif spec.default is not None:
            lo[name] = hi[name] = np.array(spec.default, dtype=float)
        else:
            raise SceneError(f"{_where(path, where_o, name)}: missing required field")
    return lo, hi


def loads(text: str, path: str = "<string>", *, drone_radius: float | None = None,
          default_name: str | None = None) -> Scene:
    """Parse and validate scene TOML text (see `load`). `path` names the text in errors and
    `Scene.path`; the scene's name, unless the text gives one, is `default_name` or the
    stem of `path`."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{path}: TOML syntax error: {e}") from None
    known = {"name", "description", "corridor", "obstacle"}
    for k in data:
        if k not in known:
            raise SceneError(f"{path}: unknown top-level key '{k}' (allowed: {', '.join(sorted(known))})")
    if "corridor" not in data or not isinstance(data["corridor"], dict):
        raise SceneError(f"{path}: missing [corridor] table")
    clo, _ = _parse_table(path, "[corridor]", data["corridor"], CORRIDOR_FIELDS, allow_range=False)
    corridor = Corridor(
        length=float(clo["length"]), width=float(clo["width"]), height=float(clo["height"]),
        goal_y=float(clo["goal_y"]), start=tuple(float(v) for v in clo["start"]),
        start_jitter=tuple(float(v) for v in clo["start_jitter"]), back_y=float(clo["back_y"]),
    )
    raw_obs = data.get("obstacle", [])
    if not isinstance(raw_obs, list):
        raise SceneError(f"{path}: 'obstacle' must be an array of tables ([[obstacle]])")
    obstacles = []
    for i, t in enumerate(raw_obs):
        if not isinstance(t, dict):
            raise SceneError(f"{path}: obstacle[{i}]: expected a table, got {t!r}")
        kind = t.get("kind")
        if not isinstance(kind, str) or kind not in OBSTACLE_FIELDS:
            raise SceneError(
                f"{path}: obstacle[{i}] ({kind}): field 'kind': unknown kind {kind!r} "
                f"(known: {', '.join(OBSTACLE_FIELDS)})"
            )
        lo, hi = _parse_table(path, (i, kind), t, OBSTACLE_FIELDS[kind], True, skip=("kind",))
        obstacles.append(Obstacle(i, kind, lo, hi))
    name = data.get("name", default_name or pathlib.Path(path).stem)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name):
        # It names the scene's figures and rows in eval.py's output, so it must be a file name.
        raise SceneError(f"{path}: field 'name': expected a non-empty name of letters, digits, '_', '-' or '.', "
                         f"got {name!r}")
    scene = Scene(path=str(path), name=name, corridor=corridor, obstacles=tuple(obstacles),
                  checked_radius=DEFAULT_DRONE_RADIUS if drone_radius is None else float(drone_radius))
    _validate(scene, scene.checked_radius)
    return scene


def read_text(path) -> str:
    """A scene file's text, or SceneError naming the file."""
    p = pathlib.Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except OSError as e:
        raise SceneError(f"{p}: cannot read scene file: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise SceneError(f"{p}: not a TOML text file (not UTF-8 at byte {e.start})") from None


def load(path, *, drone_radius: float | None = None) -> Scene:
    """Read a scene file (a path, or a name or path as `scene_path` finds it, so that
    `load_world("scenes/env1.toml")` works from any directory). Raises SceneError (file,
    obstacle index and kind, field) on bad input, including an opening or a start a drone
    sphere of `drone_radius` (default DEFAULT_DRONE_RADIUS) cannot clear."""
    return load_with_text(path, drone_radius=drone_radius)[0]


def load_with_text(path, *, drone_radius: float | None = None) -> tuple[Scene, str]:
    """`load`, with the file's text: what a run or an evaluation keeps of its scene."""
    p = scene_path(path)
    text = read_text(p)
    return loads(text, str(p), drone_radius=drone_radius), text


# ----------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class Prim:
    type: int
    pos: Any
    quat: Any
    size: Any


_IDQ = (1.0, 0.0, 0.0, 0.0)


def _box(lo, hi) -> Prim:
    """Axis-aligned box between corners lo and hi (half sizes kept >= EPS_SIZE)."""
    lo = jnp.asarray(lo, jnp.float32)
    hi = jnp.asarray(hi, jnp.float32)
    return Prim(G.BOX, 0.5 * (lo + hi), jnp.array(_IDQ), jnp.maximum(0.5 * (hi - lo), EPS_SIZE))


def _capsule(a, b, r) -> Prim:
    a = jnp.asarray(a, jnp.float32)
    b = jnp.asarray(b, jnp.float32)
    half = 0.5 * jnp.linalg.norm(b - a)
    size = jnp.stack([jnp.asarray(r, jnp.float32), jnp.maximum(half, EPS_SIZE), jnp.float32(0.0)])
    return Prim(G.CAPSULE, 0.5 * (a + b), G.quat_from_z(b - a), size)


def _v(*xs):
    return jnp.stack([jnp.asarray(x, jnp.float32) for x in xs])


def _expand_cylinder(p, c: Corridor):
    # A vertical capsule whose caps lie beyond floor and ceiling: identical to a cylinder
    # inside the corridor, and a type MJX collides and ray-casts.
    h = c.height
    return [_capsule(_v(p["x"], p["y"], -p["radius"]), _v(p["x"], p["y"], h + p["radius"]), p["radius"])]


def _expand_inclined_cylinder(p, c):
    return [_capsule(_v(p["x0"], p["y"], p["z0"]), _v(p["x1"], p["y"], p["z1"]), p["radius"])]


def _expand_beam(p, c):
    w = c.width / 2 + WALL_OVERLAP
    return [_box(_v(-w, p["y"] - p["depth"] / 2, p["z"] - p["thickness"] / 2),
                 _v(w, p["y"] + p["depth"] / 2, p["z"] + p["thickness"] / 2))]


def _section_wall_with_opening(y0, y1, x_lo, x_hi, z_lo, z_hi, c):
    """Four boxes filling the section [y0, y1] except the rectangle [x_lo,x_hi] x [z_lo,z_hi]."""
    w = c.width / 2 + WALL_OVERLAP
    return [
        _box(_v(-w, y0, 0.0), _v(x_lo, y1, c.height)),
        _box(_v(x_hi, y0, 0.0), _v(w, y1, c.height)),
        _box(_v(x_lo, y0, 0.0), _v(x_hi, y1, z_lo)),
        _box(_v(x_lo, y0, z_hi), _v(x_hi, y1, c.height)),
    ]


def _expand_window(p, c):
    cx, cz = p["center"][0], p["center"][1]
    w, h = p["size"][0], p["size"][1]
    return _section_wall_with_opening(
        p["y"] - p["depth"] / 2, p["y"] + p["depth"] / 2, cx - w / 2, cx + w / 2, cz - h / 2, cz + h / 2, c
    )


def _expand_s_curve(p, c):
    w = c.width / 2 + WALL_OVERLAP
    t = p["thickness"]
    y0, y1 = p["y"], p["y"] + p["length"]
    return [
        _box(_v(-w, y0, 0.0), _v(c.width / 2 - p["gap"], y0 + t, c.height)),  # gap on the right
        _box(_v(-c.width / 2 + p["gap"], y1 - t, 0.0), _v(w, y1, c.height)),  # then on the left
    ]


def _expand_u_channel(p, c):
    w = c.width / 2 + WALL_OVERLAP
    y0, y1 = p["y"], p["y"] + p["length"]
    xl, xh = p["x"] - p["width"] / 2, p["x"] + p["width"] / 2
    return [
        _box(_v(-w, y0, 0.0), _v(xl, y1, c.height)),
        _box(_v(xh, y0, 0.0), _v(w, y1, c.height)),
        _box(_v(xl, y0, 0.0), _v(xh, y1, p["floor"])),
    ]


def _expand_arch(p, c):
    """Section wall with a rectangular opening topped by a half-disc (paper's arched passage).

    The two spandrels beside the half-disc are ARCH_SLICES slabs each; every slab leaves the
    chord at its upper edge open, so the solid covers the true arch (conservative by at most
    one slab's chord change).
    """
    w = c.width / 2 + WALL_OVERLAP
    y0, y1 = p["y"] - p["depth"] / 2, p["y"] + p["depth"] / 2
    r = p["width"] / 2
    x, top = p["x"], p["height"]
    prims = [
        _box(_v(-w, y0, 0.0), _v(x - r, y1, c.height)),
        _box(_v(x + r, y0, 0.0), _v(w, y1, c.height)),
        _box(_v(x - r, y0, top + r), _v(x + r, y1, c.height)),
    ]
    for i in range(ARCH_SLICES):
        z_lo = top + r * i / ARCH_SLICES
        z_hi = top + r * (i + 1) / ARCH_SLICES
        chord = r * jnp.sqrt(jnp.maximum(1.0 - ((i + 1) / ARCH_SLICES) ** 2, 0.0))
        prims.append(_box(_v(x - r, y0, z_lo), _v(x - chord, y1, z_hi)))
        prims.append(_box(_v(x + chord, y0, z_lo), _v(x + r, y1, z_hi)))
    return prims


def _expand_box(p, c):
    return [Prim(G.BOX, jnp.asarray(p["pos"], jnp.float32), G.euler_xyz_quat(p["euler"]),
                 0.5 * jnp.asarray(p["size"], jnp.float32))]


def _expand_capsule(p, c):
    return [_capsule(p["from"], p["to"], p["radius"])]


def _expand_sphere(p, c):
    r = jnp.asarray(p["radius"], jnp.float32)
    z = jnp.float32(0.0)
    return [Prim(G.SPHERE, jnp.asarray(p["pos"], jnp.float32), jnp.array(_IDQ), jnp.stack([r, z, z]))]


EXPAND: dict[str, Callable] = {
    "cylinder": _expand_cylinder,
    "inclined_cylinder": _expand_inclined_cylinder,
    "beam": _expand_beam,
    "window": _expand_window,
    "s_curve": _expand_s_curve,
    "u_channel": _expand_u_channel,
    "arch": _expand_arch,
    "box": _expand_box,
    "capsule": _expand_capsule,
    "sphere": _expand_sphere,
}


def _walls(c: Corridor) -> list[Prim]:
    """Floor, ceiling, side walls and back wall as planes whose normals face inside."""
    def plane(point, normal):
        n = jnp.asarray(normal, jnp.float32)
        return Prim(G.PLANE, jnp.asarray(point, jnp.float32), G.quat_from_z(n), jnp.array([0.0, 0.0, 0.1]))
    return [
        plane([0.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
        plane([0.0, 0.0, c.height], [0.0, 0.0, -1.0]),
        plane([-c.width / 2, 0.0, 0.0], [1.0, 0.0, 0.0]),
        plane([c.width / 2, 0.0, 0.0], [-1.0, 0.0, 0.0]),
        plane([0.0, c.back_y, 0.0], [0.0, 1.0, 0.0]),
    ]


NUM_WALLS = 5


def prim_aabb(prim: Prim):
    """World-frame axis-aligned bounds (lo, hi) of a non-plane primitive."""
    if prim.type == G.SPHERE:
        r = prim.size[0]
        return prim.pos - r, prim.pos + r
    if prim.type == G.CAPSULE:
        axis = G.quat_rotate(prim.quat, jnp.array([0.0, 0.0, 1.0])) * prim.size[1]
        ext = jnp.abs(axis) + prim.size[0]
        return prim.pos - ext, prim.pos + ext
    # box: |R| s per world axis
    ext = sum(jnp.abs(G.quat_rotate(prim.quat, e * prim.size[i])) for i, e in enumerate(jnp.eye(3)))
    return prim.pos - ext, prim.pos + ext


def _rbound(prim: Prim):
    if prim.type == G.PLANE:
        return jnp.float32(0.0)
    if prim.type == G.SPHERE:
        return prim.size[0]
    if prim.type == G.CAPSULE:
        return prim.size[0] + prim.size[1]
    return jnp.linalg.norm(prim.size)


def _aabb_local(prim: Prim):
    """MuJoCo's geom_aabb row (local centre, local half sizes) for a non-plane primitive."""
    s = prim.size
    z = jnp.zeros(3, jnp.float32)
    if prim.type == G.SPHERE:
        return jnp.concatenate([z, jnp.stack([s[0], s[0], s[0]])])
    if prim.type == G.CAPSULE:
        return jnp.concatenate([z, jnp.stack([s[0], s[0], s[0] + s[1]])])
    return jnp.concatenate([z, s])


@struct.dataclass
class Layout:
    """Per-world static geometry: one row per static geom slot, one per obstacle.

    geom_pos [G, 3], geom_quat [G, 4] (w first), geom_size [G, 3] (MuJoCo's meaning per
    type), geom_rbound [G], geom_aabb [G, 6]; obstacle_y [N_b, 2]: each obstacle's near and far
    y extent (the paper's r1 counts an obstacle as passed when the drone crosses its far
    edge, eq. 26).
    """

    geom_pos: jax.Array
    geom_quat: jax.Array
    geom_size: jax.Array
    geom_rbound: jax.Array
    geom_aabb: jax.Array
    obstacle_y: jax.Array


def _expand_scene(obstacles, corridor: Corridor, params: list[dict]) -> tuple[list[Prim], list[tuple[int, int]], jax.Array]:
    prims = _walls(corridor)
    spans = []
    ys = []
    for o, p in zip(obstacles, params):
        sub = EXPAND[o.kind](p, corridor)
        spans.append((len(prims), len(prims) + len(sub)))
        prims.extend(sub)
        lo = jnp.min(jnp.stack([prim_aabb(q)[0][1] for q in sub]))
        hi = jnp.max(jnp.stack([prim_aabb(q)[1][1] for q in sub]))
        ys.append(jnp.stack([lo, hi]))
    obstacle_y = jnp.stack(ys) if ys else jnp.zeros((0, 2), jnp.float32)
    return prims, spans, obstacle_y


def _layout_from(prims: list[Prim], obstacle_y) -> Layout:
    planes_aabb = jnp.array([0.0, 0.0, -5e9, 1e10, 1e10, 5e9], jnp.float32)
    return Layout(
        geom_pos=jnp.stack([p.pos for p in prims]).astype(jnp.float32),
        geom_quat=jnp.stack([p.quat for p in prims]).astype(jnp.float32),
        geom_size=jnp.stack([p.size for p in prims]).astype(jnp.float32),
        geom_rbound=jnp.stack([_rbound(p) for p in prims]).astype(jnp.float32),
        geom_aabb=jnp.stack([planes_aabb if p.type == G.PLANE else _aabb_local(p) for p in prims]).astype(jnp.float32),
        obstacle_y=obstacle_y.astype(jnp.float32),
    )


# ----------------------------------------------------------------------------- validation


def _point_in_section(c: Corridor, x, z) -> bool:
    return -c.width / 2 - 1e-9 <= x <= c.width / 2 + 1e-9 and -1e-9 <= z <= c.height + 1e-9


def _opening_across(what: str, p: dict, W: float) -> list[tuple[str, str]]:
    """An opening `width` wide centred on `x` must fit inside the corridor's width W."""
    if p["width"] >= W:
        return [("width", f"{what} width {p['width']:g} is not smaller than the corridor width {W:g}")]
    if abs(p["x"]) + p["width"] / 2 > W / 2:
        return [("x", f"{what} centred at x = {p['x']:g} leaves the section")]
    return []


def _narrow(what: str, opening: float, r: float) -> str | None:
    """Why an opening `opening` m across stops the drone (a sphere of radius r), or None."""
    if opening < 2 * r:
        return f"{what} is {opening:.3g} m, too narrow for the drone ({2 * r:g} m across)"
    return None


def _section_clearance(c: Corridor, a, b, r: float, step: float = 0.05) -> float:
    """The largest clearance (m) from any point of the corridor's x-z section to both its
    walls and the 2-D stadium of radius r around segment a-b: the radius of the largest
    sphere that passes an inclined cylinder, on a `step` grid."""
    x, z = np.meshgrid(np.arange(-c.width / 2, c.width / 2 + 1e-9, step), np.arange(0.0, c.height + 1e-9, step))
    q = np.stack([x.ravel(), z.ravel()], -1)
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    t = np.clip(((q - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    to_cylinder = np.linalg.norm(q - (a + t[:, None] * ab), axis=-1) - r
    to_walls = np.minimum.reduce([q[:, 0] + c.width / 2, c.width / 2 - q[:, 0], q[:, 1], c.height - q[:, 1]])
    return float(np.max(np.minimum(to_cylinder, to_walls)))


def _check_kind(o: Obstacle, p: dict, c: Corridor, r: float) -> list[tuple[str, str]]:
    """Kind-specific geometric rules at one set of field values -> [(field, problem)]: the
    obstacle stays in the section and leaves an opening a drone of radius r fits through (free-form
    box, capsule and sphere are checked against the corridor and the start only)."""
    bad = []
    W, H = c.width, c.height
    k = o.kind
    if k == "cylinder":
        if abs(p["x"]) > W / 2:
            bad.append(("x", f"column centre x = {p['x']:g} is outside the corridor |x| <= {W / 2:g}"))
        elif 2 * p["radius"] >= W:
            bad.append(("radius", f"column of radius {p['radius']:g} blocks the {W:g} m wide corridor"))
        elif why := _narrow("the wider gap beside the column", W / 2 + abs(p["x"]) - p["radius"], r):
            bad.append(("radius", why))
    elif k == "inclined_cylinder":
        for f in ("0", "1"):
            if not _point_in_section(c, p["x" + f], p["z" + f]):
                bad.append(("x" + f, f"end point ({p['x' + f]:g}, {p['z' + f]:g}) is outside the section"))
        if not bad and np.allclose((p["x0"], p["z0"]), (p["x1"], p["z1"])):
            bad.append(("x1", f"both end points are ({p['x0']:g}, {p['z0']:g}): a bar needs two distinct ends"))
        free = _section_clearance(c, (p["x0"], p["z0"]), (p["x1"], p["z1"]), p["radius"])
        if not bad and (why := _narrow("the widest opening left beside the cylinder", 2 * free, r)):
            bad.append(("radius", why))
    elif k == "beam":
        if not 0 < p["z"] < H:
            bad.append(("z", f"beam height z = {p['z']:g} is outside (0, {H:g})"))
        elif p["thickness"] >= H:
            bad.append(("thickness", f"beam of thickness {p['thickness']:g} fills the {H:g} m high section"))
        elif why := _narrow("the larger gap above or below the beam",
                            max(p["z"] - p["thickness"] / 2, H - p["z"] - p["thickness"] / 2), r):
            bad.append(("z", why))
    elif k == "window":
        cx, cz = p["center"]
        w, h = p["size"]
        if w >= W or h >= H:
            bad.append(("size", f"opening {w:g} x {h:g} is not smaller than the section {W:g} x {H:g}"))
        elif not (-W / 2 <= cx - w / 2 and cx + w / 2 <= W / 2 and 0 <= cz - h / 2 and cz + h / 2 <= H):
            bad.append(("center", f"opening centred at ({cx:g}, {cz:g}) of {w:g} x {h:g} leaves the section"))
        elif why := _narrow("the window's smaller side", min(w, h), r):
            bad.append(("size", why))
    elif k == "s_curve":
        if p["gap"] >= W:
            bad.append(("gap", f"gap {p['gap']:g} is not smaller than the width {W:g}"))
        elif why := _narrow("the gap", p["gap"], r):
            bad.append(("gap", why))
        if p["length"] < 2 * p["thickness"]:
            bad.append(("length", f"length {p['length']:g} is shorter than two walls of {p['thickness']:g}"))
    elif k == "u_channel":
        bad += _opening_across("trough", p, W)
        if p["floor"] >= H:
            bad.append(("floor", f"trough floor {p['floor']:g} is not below the ceiling {H:g}"))
        elif why := _narrow("the trough's height above its floor", H - p["floor"], r):
            bad.append(("floor", why))
        if not bad and (why := _narrow("the trough's width", p["width"], r)):
            bad.append(("width", why))
    elif k == "arch":
        bad += _opening_across("arch", p, W)
        if p["height"] + p["width"] / 2 >= H:
            bad.append(("height", f"arch top {p['height'] + p['width'] / 2:g} reaches the ceiling {H:g}"))
        if not bad and (why := _narrow("the arch's width", p["width"], r)):
            bad.append(("width", why))
    elif k == "capsule":
        if np.allclose(p["from"], p["to"]):
            bad.append(("to", f"'from' and 'to' are the same point {list(p['from'])}: a sphere is the kind for that"))
    return bad


def _validate(scene: Scene, r: float | None = None) -> None:
    """Refuse a scene whose corridor, start or obstacles (at nominal values and both ends of
    their ranges) a drone sphere of radius r (default DEFAULT_DRONE_RADIUS) cannot fly."""
    r = DEFAULT_DRONE_RADIUS if r is None else r
    path, c = scene.path, scene.corridor
    if c.goal_y > c.length:
        raise SceneError(f"{path}: [corridor]: field 'goal_y': goal {c.goal_y:g} is beyond the length {c.length:g}")
    if c.back_y >= 0 or c.back_y >= c.start[1]:
        raise SceneError(f"{path}: [corridor]: field 'back_y': back wall {c.back_y:g} must lie behind the start")
    sx, sy, sz = c.start
    jx, jy, jz = c.start_jitter
    if not (abs(sx) + jx < c.width / 2 and 0 < sz - jz and sz + jz < c.height and c.back_y < sy - jy < c.goal_y):
        raise SceneError(
            f"{path}: [corridor]: field 'start': start {list(c.start)} with jitter {list(c.start_jitter)} "
            f"is not inside the corridor (|x| < {c.width / 2:g}, 0 < z < {c.height:g}, {c.back_y:g} < y < goal)"
        )
    # Check every obstacle at its nominal value and at the low and high ends of its ranges.
    for o in scene.obstacles:
        where_o = (o.index, o.kind)
        for label, vals in (("", o.nominal()), (" (at the low end of its ranges)", o.lo), (" (at the high end of its ranges)", o.hi)):
            pv = {k: (v.tolist() if v.ndim else float(v)) for k, v in vals.items()}
            for field, why in _check_kind(o, pv, c, r):
                raise SceneError(f"{_where(path, where_o, field)}: {why}{label}")
            sub = EXPAND[o.kind]({k: jnp.asarray(v) for k, v in vals.items()}, c)
            lo = np.min([np.asarray(prim_aabb(q)[0]) for q in sub], axis=0)
            hi = np.max([np.asarray(prim_aabb(q)[1]) for q in sub], axis=0)
            inside = (
                hi[0] > -c.width / 2 and lo[0] < c.width / 2 and hi[2] > 0 and lo[2] < c.height
                and lo[1] >= c.back_y and hi[1] <= c.length
            )
            if not inside:
                field = "y" if "y" in vals else ("pos" if "pos" in vals else "from")
                raise SceneError(
                    f"{_where(path, where_o, field)}: obstacle spans x [{lo[0]:.3g}, {hi[0]:.3g}], "
                    f"y [{lo[1]:.3g}, {hi[1]:.3g}], z [{lo[2]:.3g}, {hi[2]:.3g}], outside the corridor "
                    f"(x within +-{c.width / 2:g}, y in [{c.back_y:g}, {c.length:g}], z in [0, {c.height:g}]){label}"
                )
    # The start (and the corners of its jitter box) must be clear of every obstacle; for a
    # family, `compile` checks sampled layouts too.
    prims, spans, _ = _expand_scene(scene.obstacles, c, [o.nominal() for o in scene.obstacles])
    corners = _start_corners(c)
    for o, (a, b) in zip(scene.obstacles, spans):
        for q in prims[a:b]:
            d = np.asarray(G.geom_sdf(q.type, q.pos, q.quat, q.size, jnp.asarray(corners, jnp.float32)))
            if np.min(d) < r:
                raise SceneError(
                    f"{_where(path, (o.index, o.kind), 'y' if 'y' in o.lo else 'pos')}: the start "
                    f"{list(c.start)} (jitter {list(c.start_jitter)}) lies inside or within the drone's "
                    f"radius {r:g} m of this obstacle"
                )


def _start_corners(c: Corridor) -> np.ndarray:
    """The start and the corners and edge midpoints of its jitter box, [27, 3]."""
    return np.array(c.start) + np.array(c.start_jitter) * np.array(
        [[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], dtype=float
    )


FAMILY_CHECK_LAYOUTS = 128


def _draw(o: Obstacle, key) -> dict:
    """One uniform draw of an obstacle's fields within their ranges (fixed fields stay)."""
    p = {}
    for k, name in zip(jax.random.split(key, len(o.lo)), sorted(o.lo)):
        lo = jnp.asarray(o.lo[name], jnp.float32)
        hi = jnp.asarray(o.hi[name], jnp.float32)
        p[name] = lo + (hi - lo) * jax.random.uniform(k, lo.shape)
    return p


def _check_family_start(world: "World") -> None:
    """Refuse a family whose ranges can put an obstacle on the start: `_validate` sees the
    nominal layout and the ends of each range, not what lies between (a sphere whose y
    ranges across the start); FAMILY_CHECK_LAYOUTS draws of each ranged obstacle do."""
    sc, c = world.scene, world.corridor
    corners = jnp.asarray(_start_corners(c), jnp.float32)
    rng = np.random.default_rng(0)
    for o in sc.obstacles:
        ranged = sorted(k for k in o.lo if not np.array_equal(o.lo[k], o.hi[k]))
        if not ranged:
            continue
        draws = {k: (o.lo[k] + (o.hi[k] - o.lo[k]) * rng.random((FAMILY_CHECK_LAYOUTS,) + np.shape(o.lo[k]))
                     ).astype(np.float32) for k in o.lo}

        def clearance(p, o=o):
            prims = EXPAND[o.kind](p, c)
            return jnp.min(jnp.stack([jnp.min(G.geom_sdf(q.type, q.pos, q.quat, q.size, corners)) for q in prims]))

        near = np.asarray(jax.vmap(clearance)(draws)) < world.drone_radius
        if near.any():
            raise SceneError(
                f"{_where(sc.path, (o.index, o.kind), ranged[0])}: in {int(near.sum())} of "
                f"{FAMILY_CHECK_LAYOUTS} draws of its ranges this obstacle lies on the start "
                f"{list(c.start)} (jitter {list(c.start_jitter)}) or within the drone's radius "
                f"{world.drone_radius:g} m of it; narrow its ranges ({', '.join(ranged)})"
            )


# ----------------------------------------------------------------------------- World

DEFAULT_DRONE_RADIUS = 0.25


@dataclass(frozen=True, eq=False)
class World:
    """A compiled corridor: MuJoCo model (C), MJX models, layout slots and metadata.

    `mjx_model` keeps MuJoCo's contacts (drone vs world only). `physics_model` is the same
    model with contacts off: episodes end at the first touch, and the environment detects it
    exactly from signed distances (`geometry.sdf_all`), so MJX's contact pipeline (3.2x the
    cost of the free-body dynamics at 65,536 drones on an H100, bench/BENCHMARKS.md, issue 3)
    would only compute forces for states that end the episode.
    """

    scene: Scene
    mj_model: mujoco.MjModel
    mjx_model: Any
    physics_model: Any
    geom_types: tuple  # static: MuJoCo type of each static geom slot
    obstacle_spans: tuple  # (first slot, end slot) per obstacle
    nominal: Layout
    drone_body: int
    drone_geom: int
    drone_radius: float
    airframe: Airframe

    @property
    def corridor(self) -> Corridor:
        return self.scene.corridor

    @property
    def num_geoms(self) -> int:
        return len(self.geom_types)

    @property
    def num_obstacles(self) -> int:
        return len(self.scene.obstacles)

    @property
    def goal_y(self) -> float:
        return self.corridor.goal_y

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the corridor box, x/y/z."""
        c = self.corridor
        return (np.array([-c.width / 2, c.back_y, 0.0]), np.array([c.width / 2, c.length, c.height]))

    def sample_layout(self, key) -> Layout:
        """Draw one corridor of the family (pure, jittable, vmappable over keys).

        A scene without ranges returns its nominal layout for every key.
        """
        if not self.scene.is_family:
            return self.nominal
        keys = jax.random.split(key, max(1, len(self.scene.obstacles)))
        params = [_draw(o, k) for k, o in zip(keys, self.scene.obstacles)]
        prims, _, obstacle_y = _expand_scene(self.scene.obstacles, self.corridor, params)
        return _layout_from(prims, obstacle_y)

    def model_for(self, layout: Layout, model=None):
        """`model` (default `physics_model`) with the static geom slots set from `layout`."""
        m = self.physics_model if model is None else model
        n = self.num_geoms
        return m.replace(
            geom_pos=m.geom_pos.at[:n].set(layout.geom_pos),
            geom_quat=m.geom_quat.at[:n].set(layout.geom_quat),
            geom_size=m.geom_size.at[:n].set(layout.geom_size),
            geom_rbound=m.geom_rbound.at[:n].set(layout.geom_rbound),
            geom_aabb=m.geom_aabb.at[:n].set(layout.geom_aabb),
        )

    def mj_model_for(self, layout: Layout) -> mujoco.MjModel:
        """A C MjModel copy with one (unbatched) layout, for MuJoCo's own reference checks."""
        return mujoco.MjModel.from_xml_string(self.mjcf(layout))

    def sdf(self, layout: Layout, p):
        """Signed distances [..., G] from points p [..., 3] to every static geom."""
        return G.sdf_all(self.geom_types, layout.geom_pos, layout.geom_quat, layout.geom_size, p)

    def mjcf(self, layout: Layout | None = None) -> str:
        return _mjcf(self, self.nominal if layout is None else layout)


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.asarray(v).reshape(-1))


def _mjcf_text(scene: Scene, types, layout: Layout, drone_radius, airframe: Airframe, sim_dt, integrator) -> str:
    c = scene.corridor
    names = ["floor", "ceiling", "wall_left", "wall_right", "wall_back"]
    geoms = []
    type_tag = {G.PLANE: "plane", G.BOX: "box", G.CAPSULE: "capsule", G.SPHERE: "sphere"}
    pos, quat, size = (np.asarray(a) for a in (layout.geom_pos, layout.geom_quat, layout.geom_size))
    for i, t in enumerate(types):
        if i < NUM_WALLS:
            name = names[i]
            mat = "wall"
            sz = "0 0 0.1"
        else:
            name = f"geom{i}"
            mat = "obstacle"
            sz = _fmt(size[i][: {G.BOX: 3, G.CAPSULE: 2, G.SPHERE: 1}[t]])
        geoms.append(
            f'    <geom name="{name}" type="{type_tag[t]}" pos="{_fmt(pos[i])}" quat="{_fmt(quat[i])}" '
            f'size="{sz}" material="{mat}" contype="0" conaffinity="1" group="0"/>'
        )
    ixx, iyy, izz = airframe.inertia()
    return f"""<mujoco model="{scene.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{sim_dt:.9g}" gravity="0 0 {-airframe.gravity:.9g}" integrator="{integrator}"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <asset>
    <material name="wall" rgba="0.75 0.75 0.78 1"/>
    <material name="obstacle" rgba="0.85 0.35 0.2 1"/>
    <material name="drone" rgba="0.1 0.3 0.9 1"/>
  </asset>
  <worldbody>
{chr(10).join(geoms)}
    <body name="drone" pos="{_fmt(c.start)}">
      <freejoint name="drone"/>
      <inertial pos="0 0 0" mass="{airframe.mass:.9g}" diaginertia="{ixx:.9g} {iyy:.9g} {izz:.9g}"/>
      <geom name="drone" type="sphere" size="{drone_radius:.9g}" material="drone" contype="1" conaffinity="0" group="1"/>
    </body>
  </worldbody>
</mujoco>
"""


def _mjcf(world: World, layout: Layout) -> str:
    return _mjcf_text(
        world.scene, world.geom_types, layout, world.drone_radius, world.airframe,
        float(world.mj_model.opt.timestep),
        {0: "Euler", 1: "RK4", 2: "implicit", 3: "implicitfast"}[int(world.mj_model.opt.integrator)],
    )


def compile(
    scene: Scene,
    *,
    drone_radius: float = DEFAULT_DRONE_RADIUS,
    airframe: Airframe | None = None,
    sim_dt: float = 0.01,
    integrator: str = "Euler",
) -> World:
    """Compile a Scene into a World (MjModel, mjx.Model, layout slots, metadata).

    The drone is a free body (mass and inertia from `airframe`) with a sphere collision geom
    of `drone_radius` in geom group 1 that collides only with the world (contype 1,
    conaffinity 0 vs the world's 0/1: static-static pairs are never checked). A radius other
    than the one `load` checked the scene's openings and start against (`checked_radius`,
    DEFAULT_DRONE_RADIUS by default) checks the scene again for it.
    """
    from jaxuav._mjx import mjx

    if drone_radius != scene.checked_radius:
        _validate(scene, drone_radius)

    airframe = Airframe() if airframe is None else airframe
    prims, spans, obstacle_y = _expand_scene(scene.obstacles, scene.corridor, [
        {k: jnp.asarray(v, jnp.float32) for k, v in o.nominal().items()} for o in scene.obstacles
    ])
    types = tuple(p.type for p in prims)
    nominal = _layout_from(prims, obstacle_y)
    xml = _mjcf_text(scene, types, nominal, drone_radius, airframe, sim_dt, integrator)
    try:
        mj_model = mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:
        raise SceneError(f"{scene.path}: MuJoCo rejected the compiled model: {e}") from None
    n = len(types)
    # Geoms of a layout move; MuJoCo's "same frame as body" shortcut would pin them.
    mj_model.geom_sameframe[:n] = 0
    # MuJoCo normalises quaternions and recomputes bounds; keep the layout its exact mirror.
    nominal = nominal.replace(
        geom_quat=jnp.asarray(mj_model.geom_quat[:n], jnp.float32),
        geom_rbound=jnp.asarray(mj_model.geom_rbound[:n], jnp.float32),
        geom_aabb=jnp.asarray(mj_model.geom_aabb[:n], jnp.float32),
    )
    mjx_model = mjx.put_model(mj_model)
    free = mujoco.MjModel.from_xml_string(xml)
    free.geom_sameframe[:n] = 0
    free.geom_contype[:] = 0
    free.geom_conaffinity[:] = 0
    physics_model = mjx.put_model(free)
    world = World(
        scene=scene,
        mj_model=mj_model,
        mjx_model=mjx_model,
        physics_model=physics_model,
        geom_types=types,
        obstacle_spans=tuple(spans),
        nominal=nominal,
        drone_body=mj_model.body("drone").id,
        drone_geom=mj_model.geom("drone").id,
        drone_radius=float(drone_radius),
        airframe=airframe,
    )
    if scene.is_family:
        _check_family_start(world)
    return world


def load_world(path, **kwargs) -> World:
    """`compile(load(path), **kwargs)`; `load` checks the scene against the `drone_radius`
    given, so `compile` does not check it again."""
    return compile(load(path, drone_radius=kwargs.get("drone_radius")), **kwargs)


SCENES_DIR = pathlib.Path(__file__).resolve().parent.parent / "scenes"


def scene_path(name_or_path) -> pathlib.Path:
    """A scene file by path (`.toml` may be left off), or by bare name ('env1') from the
    repository's scenes/.

    A relative path that is not found from the working directory is looked up from the
    repository's root as well, so that the default `scenes/env1.toml` (and a checkpoint's
    config that names it) works from any directory."""
    if not str(name_or_path).strip():
        raise SceneError(f"scene {str(name_or_path)!r}: empty name (expected a .toml path or a name such as 'env1')")
    p = pathlib.Path(name_or_path)
    if p.suffix != ".toml" and len(p.parts) == 1 and not p.exists():
        return SCENES_DIR / f"{p}.toml"
    for q in (p,) if p.suffix == ".toml" else (p, p.with_name(p.name + ".toml")):
        if q.exists():
            return q
        if not q.is_absolute() and (SCENES_DIR.parent / q).exists():
            return SCENES_DIR.parent / q
    return p  # not found: the error names the path as given


# ----------------------------------------------------------------------------- CLI


def summary(world: World) -> str:
    sc, c = world.scene, world.corridor
    lines = [
        f"scene {sc.name!r} ({sc.path}){' — a family with ranges' if sc.is_family else ''}",
        f"  corridor: {c.length:g} m long, {c.width:g} m wide, {c.height:g} m high; back wall y = {c.back_y:g}",
        f"  start {list(c.start)} +- {list(c.start_jitter)}; goal y = {c.goal_y:g}",
        f"  {world.num_obstacles} obstacles, {world.num_geoms} static geoms "
        f"(+1 drone sphere r = {world.drone_radius:g} m), MuJoCo ngeom = {world.mj_model.ngeom}",
    ]
    oy = np.asarray(world.nominal.obstacle_y)
    for o, (a, b), (y0, y1) in zip(sc.obstacles, world.obstacle_spans, oy):
        fields = ", ".join(
            f"{k}={_describe(o.lo[k], o.hi[k])}" for k in OBSTACLE_FIELDS[o.kind]
        )
        lines.append(f"  [{o.index}] {o.kind:<17} y {y0:6.2f}..{y1:6.2f}  {b - a} geoms  {fields}")
    return "\n".join(lines)


def _describe(lo, hi) -> str:
    if np.array_equal(lo, hi):
        return _fmt(lo).replace(" ", ",") if np.ndim(lo) else f"{float(lo):g}"
    return f"U[{_fmt(lo).replace(' ', ',')} .. {_fmt(hi).replace(' ', ',')}]"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jaxuav.scene", description="Inspect a corridor scene file.")
    ap.add_argument("file", help="scene TOML file (or a name in scenes/, e.g. env1)")
    ap.add_argument("--mjcf", metavar="OUT.xml", help="write the compiled MJCF (nominal layout)")
    ap.add_argument("--png", metavar="OUT.png", help="draw top and side views")
    ap.add_argument("--samples", type=int, default=0, help="with --png, overlay N sampled layouts of a family")
    args = ap.parse_args(argv)
    if args.samples < 0:
        ap.error(f"--samples {args.samples}: expected >= 0")
    if args.samples and not args.png:
        ap.error(f"--samples {args.samples}: the samples are drawn in the --png figure; give --png too")
    if args.png and pathlib.Path(args.png).suffix.lower() not in (".png", ".pdf", ".svg", ".jpg", ".jpeg"):
        ap.error(f"--png {args.png}: expected a file name ending in .png (or .pdf, .svg, .jpg)")
    try:
        world = load_world(scene_path(args.file))
    except SceneError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(summary(world))
    try:
        if args.mjcf:
            pathlib.Path(args.mjcf).write_text(world.mjcf())
            mujoco.MjModel.from_xml_path(args.mjcf)
            print(f"wrote {args.mjcf}")
        if args.png:
            from jaxuav import plots

            layouts = None
            if args.samples:
                keys = jax.random.split(jax.random.PRNGKey(0), args.samples)
                layouts = jax.vmap(world.sample_layout)(keys)
            plots.corridor_figure(world, layouts=layouts, path=args.png)
            print(f"wrote {args.png}")
    except OSError as e:
        print(f"error: cannot write {e.filename}: {e.strerror}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
