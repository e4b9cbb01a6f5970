"""Obstacles as primitives: each kind's fixed list of MJX-supported primitives (`Prim`,
`EXPAND`), the corridor's wall planes, their bounds, and the `Layout` pytree of one
corridor's geom slots built from them."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxuav.sim import geometry as G
from jaxuav.sim.scene.schema import Corridor

EPS_SIZE = 1e-3  # a box slot whose nominal extent vanishes (opening against a wall) keeps 1 mm
ARCH_SLICES = 4  # horizontal slabs approximating each side of the arch's half-disc
WALL_OVERLAP = 0.05  # obstacles reach this far into the side walls so no ray slips between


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


def prim_aabb(prim: Prim, xp=jnp):
    """World-frame axis-aligned bounds (lo, hi) of a non-plane primitive (`xp=numpy`: of a
    primitive of numpy arrays, on the host)."""
    if prim.type == G.SPHERE:
        r = prim.size[0]
        return prim.pos - r, prim.pos + r
    if prim.type == G.CAPSULE:
        axis = G.quat_rotate(prim.quat, xp.array([0.0, 0.0, 1.0]), xp) * prim.size[1]
        ext = xp.abs(axis) + prim.size[0]
        return prim.pos - ext, prim.pos + ext
    # box: |R| s per world axis
    ext = sum(xp.abs(G.quat_rotate(prim.quat, e * prim.size[i], xp)) for i, e in enumerate(xp.eye(3)))
    return prim.pos - ext, prim.pos + ext


def _rbound(prim: Prim, xp=jnp):
    if prim.type == G.PLANE:
        return xp.float32(0.0)
    if prim.type == G.SPHERE:
        return prim.size[0]
    if prim.type == G.CAPSULE:
        return prim.size[0] + prim.size[1]
    return xp.linalg.norm(prim.size)


def _aabb_local(prim: Prim, xp=jnp):
    """MuJoCo's geom_aabb row (local centre, local half sizes) for a non-plane primitive."""
    s = prim.size
    z = xp.zeros(3, xp.float32)
    if prim.type == G.SPHERE:
        return xp.concatenate([z, xp.stack([s[0], s[0], s[0]])])
    if prim.type == G.CAPSULE:
        return xp.concatenate([z, xp.stack([s[0], s[0], s[0] + s[1]])])
    return xp.concatenate([z, s])


def _xp(prims: list[Prim]):
    """numpy for primitives of values, jnp for traced ones (`World.sample_layout` under jit).

    `compile` builds the nominal layout outside any trace, where each jnp operation is
    dispatched alone and a stack of N arrays is an XLA program compiled anew for each N: for
    500 obstacles (1,006 geoms) 22 s in jnp, 1.7 s in numpy (2-core CPU).
    """
    traced = any(isinstance(v, jax.core.Tracer) for q in prims for v in (q.pos, q.quat, q.size))
    return jnp if traced else np


@contextlib.contextmanager
def on_host():
    """Eager jax operations on the CPU, for the one-off work of loading and compiling a scene.

    Expanding obstacles and checking a scene run the layout code eagerly, one dispatch per
    operation, and each new operation compiles a kernel for the default device first:
    loading and compiling `scenes/random.toml` compiles 114 of them (env1: 38). On an H100,
    under a profiler, that load and compile took 12.2 s, against a few seconds on a CPU.
    Arrays made inside are the CPU's; `to_default_device` moves what a World keeps. Without
    a CPU backend (JAX_PLATFORMS naming only an accelerator) the work stays where it is."""
    try:
        cpu = jax.local_devices(backend="cpu")[0]  # this process's: another's is not addressable
    except RuntimeError:
        yield
        return
    with jax.default_device(cpu):
        yield


def to_default_device(tree):
    """`tree`'s arrays on the default device, uncommitted (as arrays made there are)."""
    return jax.tree.map(lambda a: jnp.asarray(np.asarray(a)), tree)


def host(q: Prim) -> Prim:
    """The primitive with numpy arrays, for checks on the host."""
    return Prim(int(q.type), *(np.asarray(v) for v in (q.pos, q.quat, q.size)))


def _on(xp, q: Prim) -> Prim:
    return q if xp is jnp else host(q)


@struct.dataclass
class Layout:
    """Per-world static geometry: one row per static geom slot, one per obstacle.

    geom_pos [G, 3], geom_quat [G, 4] (w first), geom_size [G, 3] (MuJoCo's meaning per
    type), geom_rbound [G], geom_aabb [G, 6]; obstacle_y [N_b, 2]: each obstacle's near and far
    y extent (the paper's r1 counts an obstacle as passed when the drone crosses its far
    edge, eq. 26); obstacle_present [N_b] bool: whether it is in the corridor (always, but in
    a pool's layouts, where the obstacles not drawn are parked behind the back wall: `pool`).
    """

    geom_pos: jax.Array
    geom_quat: jax.Array
    geom_size: jax.Array
    geom_rbound: jax.Array
    geom_aabb: jax.Array
    obstacle_y: jax.Array
    obstacle_present: jax.Array


def _expand_scene(obstacles, corridor: Corridor, params: list[dict]) -> tuple[list[Prim], list[tuple[int, int]], jax.Array]:
    prims = _walls(corridor)
    spans = []
    for o, p in zip(obstacles, params):
        sub = EXPAND[o.kind](p, corridor)
        spans.append((len(prims), len(prims) + len(sub)))
        prims.extend(sub)
    xp = _xp(prims)
    prims = [_on(xp, q) for q in prims]
    ys = []
    for a, b in spans:
        lo = xp.min(xp.stack([prim_aabb(q, xp)[0][1] for q in prims[a:b]]))
        hi = xp.max(xp.stack([prim_aabb(q, xp)[1][1] for q in prims[a:b]]))
        ys.append(xp.stack([lo, hi]))
    obstacle_y = jnp.asarray(xp.stack(ys) if ys else xp.zeros((0, 2), xp.float32), jnp.float32)
    return prims, spans, obstacle_y


def _layout_from(prims: list[Prim], obstacle_y) -> Layout:
    """The layout of `prims` (walls first), every obstacle present."""
    xp = _xp(prims)
    prims = [_on(xp, q) for q in prims]
    planes_aabb = xp.array([0.0, 0.0, -5e9, 1e10, 1e10, 5e9], xp.float32)

    def stack(rows):
        return jnp.asarray(xp.stack(rows), jnp.float32)

    return Layout(
        geom_pos=stack([p.pos for p in prims]),
        geom_quat=stack([p.quat for p in prims]),
        geom_size=stack([p.size for p in prims]),
        geom_rbound=stack([_rbound(p, xp) for p in prims]),
        geom_aabb=stack([planes_aabb if p.type == G.PLANE else _aabb_local(p, xp) for p in prims]),
        obstacle_y=jnp.asarray(obstacle_y, jnp.float32),
        obstacle_present=jnp.ones(np.shape(obstacle_y)[0], bool),
    )
