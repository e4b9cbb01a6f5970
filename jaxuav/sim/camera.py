"""Ray-cast forward depth camera and depth -> grayscale (DESIGN.md "Camera"; paper 5.1.2).

    Camera(height=144, width=256, fov_deg=90, max_range=20, mount_pos, mount_quat)
    pixel_dirs(camera)            -> float32 [H, W, 3] unit ray directions, body frame
    render_depth(world, layout, pos, quat, camera)      -> float32 [H, W] range along each ray
    render_gray(world, layout, pos, quat, camera)       -> uint8 [H, W]
    to_grayscale(depth, max_range)                      -> uint8 [H, W], near bright
    render_depth_mjx(world, layout, pos, quat, camera)  -> the same depth through `mjx.ray`
                                                           (the speed baseline)
    sample_poses(world, layout, n, seed, ...)           -> collision-free test/bench poses
    kernel_op_counts(geom_types)                        -> per-ray cost of the pixel kernel

All of them take one drone (pos [3], quat [4] w first, world frame) and one layout; `vmap`
over drones, and over layouts for a family (`World.sample_layout`), under `jit`. `world` and
`camera` are static (hashable): close over them or pass them as static arguments.

Camera model. A pinhole at `mount_pos` on the body, rotated by `mount_quat` (camera -> body;
identity looks along body +y, image right = body +x, image up = body +z). Pixel (i, j), row 0
at the top and column 0 at the left, looks along c = (x_j, 1, z_i) in the camera frame with
x_j = (j + 1/2 - W/2) / f, z_i = (H/2 - i - 1/2) / f, f = (W/2) / tan(fov/2) (square pixels:
the vertical field of view at 144 x 256, 90 degrees, is 58.7 degrees). Depth is the range along
the ray (distance from the camera origin to the hit), misses and hits beyond `max_range`
clamp to `max_range`. Only the static world geoms (layout slots 0..G-1) are intersected, so
the drone never sees itself. Semantics are MuJoCo's `mj_ray` (the reference in the tests):
planes are one-sided (hit only from the side their local +z faces) and infinite (the World
compiles them with size 0 0); from inside a box, capsule or sphere the exit is seen.

The fast path (`render_depth`)
------------------------------
Two stages. Per drone, once: the camera rotation Rc = R(quat) R_mount and origin o, then for
every static geom g the camera -> geom-local rotation M_g = R_g^T Rc and local origin
R_g^T (o - p_g), folded into a few scalars per geom (12 per box, 4 per plane, 17 per capsule,
5 per sphere: scaled slab rows, quadratic constants, ...; 121 used for env1, 253 for env3),
in one float32 vector with STRIDE = 20 slots per geom (16-byte aligned rows). It is one
elementwise expression over geoms ending in one stack. An `optimization_barrier` keeps this
per-drone work out of the per-pixel kernel (XLA would otherwise be free to fuse it into the
pixel loop and redo it for every pixel).

Per pixel: one elementwise expression on (drones, H, W) arrays, static geoms unrolled in
Python (grouped by type), no per-geom intermediates. The local ray direction for geom g is
M_g c, two FMAs per component, because c = (x_j, 1, z_i) is left unnormalised: the ray
parameter s (point = o + s Rc c) is turned into range s |c| once at the end, from a
precomputed |c| table. The running minimum is kept as the uint32 bits of s: for s >= 0 the bit
patterns order like the values, and every negative s, -0.0 and NaN sorts above +inf, so one
integer `min` both rejects "behind the origin" or invalid candidates and keeps the nearest.
It starts at the bits of (a hair above) max_range / |c|, so far hits and misses clamp for
free. Per geom type, per ray (counted on the jaxpr by `kernel_op_counts`; ops = elementwise
jnp ops, instr = ops minus the mul+add pairs a GPU compiler contracts to FMAs):

  type      ops  instr  div  sqrt   what
  plane       6     4    1    0     den = -(M c)_z; s = h'/den; umin. h' = height of the origin
                                    above the plane, +inf behind it (one-sided), so moving
                                    away or from behind never yields s >= 0 below +inf
  box        33    27    3    0     slab k: t_lo = 1/((M c)_k / lo_k) (row k pre-scaled by
                                    1/lo_k per drone), t_hi = (hi_k/lo_k) t_lo; near/far =
                                    min/max; entry = max, exit = min over axes; entry, or the
                                    exit from inside; reject entry > exit; umin
  capsule    68    48    1    2     nearest (from inside: farthest) root of the infinite
                                    cylinder; past an end, that end sphere's root (MuJoCo
                                    tries cylinder and both caps: 3 sqrt, 3 div). Quadratics in
                                    Lagrange form, |o|^2|l|^2 - (o.l)^2 = |o x l|^2, so grazing
                                    rays lose no float32 digits to cancellation
  sphere     28    19    0    1     the same for a sphere
  (+2 per ray: range = min(s |c|, max_range))

  scene           geoms                          ops   instr  flops  div  sqrt
  env1, env2      5 planes, 7 boxes, 1 capsule   331    259    403   27    2
  env3            5 planes, 18 boxes, 1 capsule  694    556    832   60    2
  random          5 planes, 7 boxes, 1 capsule,  359    278    440   27    3
                  1 sphere

Rotated boxes cost exactly what axis-aligned ones cost: the rotation lives in M_g, per drone.
Knowing that boxes are axis-aligned would let all of them share one world-frame direction and
its 3 reciprocals (21 instead of 27 instructions + 3 div per box: ~1.4x for env1, ~1.6x for
env3), but
alignment is layout data, and the kernel branches statically only on geom type, so there is no
such special case.

Floor. A float32 division or square root is one MUFU op (16/clk/SM, its own pipe) plus a few
FMA-pipe instructions (assumed 4 per div, 6 per sqrt). env1: ~379 FMA-pipe instructions and 29
MUFU ops per ray; env3: ~808 and 62. An H100 SXM issues 132 SMs x 128 lanes x 1.98 GHz =
3.3e13 lane-instructions/s (4.2e12 MUFU/s), so the compute floor is ~8.8e10 rays/s for env1
(2.4e6 frames/s at 144 x 256) and ~4.1e10 rays/s for env3 (1.1e6 frames/s); counting FLOPs
(FMA = 2) instead, 403 and 832 flops/ray against 67 TFLOP/s give 1.7e11 and 8.0e10 rays/s.
Each pixel also loads its drone's scalars (121 for env1, 253 for env3: broadcast loads, L1
hits, shared by the pixels one thread computes when XLA unrolls the loop): if XLA does not
amortise them, the load/store pipe (a quarter of the FMA rate) rather than arithmetic can be
the limit.
Memory: the only per-pixel traffic is the output, 4 B/pixel = 147,456 B per 144 x 256 frame
(36,864 B when `to_grayscale` fuses into the same kernel), plus per-pixel tables that all
drones share (x, z, |c|, 1/|c|, max_range/|c|: L2-resident) and the per-drone scalars. At
3.35 TB/s the depth output alone allows 2.3e7 frames/s, so the kernel is compute bound by an
order of magnitude, provided it is one fusion (no (geoms, pixels) intermediates; the bench
prints the kernel count). `bench/bench_camera.py` prints these numbers and the fraction
achieved.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend.core import Literal as _Literal

from jaxuav.fields import check, static
from jaxuav.sim import geometry as G
from jaxuav.sim._mjx import mjx

__all__ = [
    "Camera",
    "DEFAULT_CAMERA",
    "pixel_grid",
    "pixel_dirs",
    "render_depth",
    "render_gray",
    "to_grayscale",
    "render_depth_mjx",
    "sample_poses",
    "params_per_geom",
    "kernel_op_counts",
]

PARAMS = {G.PLANE: 4, G.BOX: 12, G.CAPSULE: 17, G.SPHERE: 5}
_TINY = 1e-30  # keeps divisions finite where MuJoCo's tests are on exact zeros
_LO_MIN = 1e-20  # smallest |slab bound| a box row is scaled by
STRIDE = 20  # per-drone scalars per geom slot (max(PARAMS) = 17, padded for 16-byte rows)


def params_per_geom(geom_type: int) -> int:
    """Per-drone scalars the fast path keeps for one geom of this type."""
    try:
        return PARAMS[geom_type]
    except KeyError:
        raise ValueError(
            f"camera: geom type {geom_type} ({G.TYPE_NAMES.get(geom_type, '?')}) is not supported; "
            f"the World emits only planes, boxes, capsules and spheres"
        ) from None


# ----------------------------------------------------------------------------- spec


@dataclass(frozen=True)
class Camera:
    """Static camera spec (hashable: a jit static argument); the `env.camera` config section.

    Row 0 of an image is its top, column 0 its left; pixels are square, so the vertical field
    of view follows from the horizontal one and the image's aspect.
    """

    height: int = static(144, "image height in pixels (paper 5.1.2: 144)")
    width: int = static(256, "image width in pixels (paper 5.1.2: 256)")
    fov_deg: float = static(90.0, "horizontal field of view, degrees")
    max_range: float = static(20.0, "depth clamp in metres; misses and farther hits read max_range")
    mount_pos: tuple[float, float, float] = static((0.0, 0.0, 0.0), "camera origin in the body frame, metres")
    mount_quat: tuple[float, float, float, float] = static(
        (1.0, 0.0, 0.0, 0.0), "camera -> body rotation (w, x, y, z); identity looks along body +y")

    def __post_init__(self):
        check(self)
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "fov_deg", float(self.fov_deg))
        object.__setattr__(self, "max_range", float(self.max_range))
        mq = tuple(float(v) for v in self.mount_quat)
        n = math.sqrt(sum(v * v for v in mq))
        object.__setattr__(self, "mount_pos", tuple(float(v) for v in self.mount_pos))
        object.__setattr__(self, "mount_quat", tuple(v / n for v in mq))

    def problems(self) -> list[str]:
        out = []
        for name in ("height", "width"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                out.append(f"{name} = {v!r}: expected a positive integer")
        if not 0.0 < float(self.fov_deg) < 180.0:
            out.append(f"fov_deg = {self.fov_deg!r}: expected a value in (0, 180)")
        if not float(self.max_range) > 0.0 or not math.isfinite(float(self.max_range)):
            out.append(f"max_range = {self.max_range!r}: expected a positive number")
        if len(tuple(self.mount_pos)) != 3:
            out.append(f"mount_pos = {self.mount_pos!r}: expected 3 numbers")
        mq = tuple(float(v) for v in self.mount_quat)
        if len(mq) != 4 or math.sqrt(sum(v * v for v in mq)) == 0.0:
            out.append(f"mount_quat = {self.mount_quat!r}: expected 4 numbers, not all zero")
        return out

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def focal(self) -> float:
        """Focal length in pixels."""
        return (self.width / 2) / math.tan(math.radians(self.fov_deg) / 2)

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2 * math.atan((self.height / 2) / self.focal))


DEFAULT_CAMERA = Camera()


def _quat_mat_np(q) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


@functools.lru_cache(maxsize=64)
def _tables64(camera: Camera):
    H, W, f = camera.height, camera.width, camera.focal
    x = (np.arange(W, dtype=np.float64) + 0.5 - W / 2) / f  # right
    z = (H / 2 - np.arange(H, dtype=np.float64) - 0.5) / f  # up; row 0 is the top
    X, Z = np.meshgrid(x, z)  # [H, W]
    n = np.sqrt(X * X + 1.0 + Z * Z)
    return x, z, n


def pixel_grid(camera: Camera = DEFAULT_CAMERA):
    """(x [W], z [H]) float64: pixel (i, j) looks along (x_j, 1, z_i) in the camera frame."""
    x, z, _ = _tables64(camera)
    return x.copy(), z.copy()


def pixel_dirs(camera: Camera = DEFAULT_CAMERA, dtype=np.float32) -> np.ndarray:
    """Unit ray directions [H, W, 3] in the body frame (mount rotation applied), from float64."""
    x, z, n = _tables64(camera)
    X, Z = np.meshgrid(x, z)
    c = np.stack([X, np.ones_like(X), Z], -1) / n[..., None]
    d = c @ _quat_mat_np(camera.mount_quat).T  # float64 numpy, not a device matmul
    return d.astype(dtype)


@functools.lru_cache(maxsize=64)
def _tables32(camera: Camera):
    x, z, n = _tables64(camera)
    H, W = camera.shape
    return dict(
        x=np.broadcast_to(x[None, :], (H, W)).astype(np.float32),
        z=np.broadcast_to(z[:, None], (H, W)).astype(np.float32),
        nrm=n.astype(np.float32),
        inv=(1.0 / n).astype(np.float32),
        # a hair above max_range / |c|, so that s |c| >= max_range and misses clamp exactly
        smax=(camera.max_range / n * (1 + 1e-6)).astype(np.float32),
    )


# ----------------------------------------------------------------------------- per drone


def _quat_mat(q, normalise=True):
    """3x3 rotation (nested lists of entries) of a (w, x, y, z) quaternion on axis 0."""
    if normalise:
        q = q / jnp.sqrt(jnp.sum(q * q, axis=0))
    w, x, y, z = q[0], q[1], q[2], q[3]
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]


def _check_types(geom_types):
    types = tuple(int(t) for t in geom_types)
    for t in types:
        params_per_geom(t)  # unsupported types fail loudly
    return types


def _lin(vals, coeffs):
    """sum(v * c) with static float coefficients, skipping zeros (exact for 0 and 1)."""
    terms = [v if float(c) == 1.0 else v * float(c) for v, c in zip(vals, coeffs) if float(c) != 0.0]
    return sum(terms[1:], terms[0]) if terms else jnp.zeros_like(vals[0])


def _drone_params(geom_types, layout, pos, quat, camera: Camera):
    """Per-drone scalars, float32 [G * STRIDE]: geom g's at g * STRIDE (its first PARAMS[type]).

    Elementwise (no matmuls) on arrays over geoms: every row is computed for every geom and the
    geom's type picks it (static masks), so the whole stage is one elementwise expression
    ending in one stack, which XLA compiles as one small kernel per call.
    """
    types = _check_types(geom_types)
    pos = jnp.asarray(pos, jnp.float32)
    quat = jnp.asarray(quat, jnp.float32)
    Rb = _quat_mat(quat)
    Rm = _quat_mat_np(camera.mount_quat)
    Rc = [[_lin([Rb[a][n] for n in range(3)], Rm[:, b]) for b in range(3)] for a in range(3)]
    o = [pos[a] + _lin(Rb[a], camera.mount_pos) for a in range(3)]
    gp = jnp.asarray(layout.geom_pos, jnp.float32)
    gs = jnp.asarray(layout.geom_size, jnp.float32)
    gq = jnp.asarray(layout.geom_quat, jnp.float32)
    gq = gq / jnp.sqrt(jnp.sum(gq * gq, axis=-1, keepdims=True))
    Rg = _quat_mat(gq.T, normalise=False)  # entries [G]
    dif = [o[a] - gp[:, a] for a in range(3)]
    ol = [sum(Rg[n][k] * dif[n] for n in range(3)) for k in range(3)]  # local origin [G]
    M = [[sum(Rg[n][k] * Rc[n][m] for n in range(3)) for m in range(3)] for k in range(3)]
    rows = {}
    present = set(types)
    if G.PLANE in present:
        h = ol[2]
        h_eff = jnp.where(h >= 0, jnp.maximum(h, _TINY), jnp.inf)  # one-sided
        rows[G.PLANE] = [-M[2][0], -M[2][1], -M[2][2], h_eff]
    if G.BOX in present:
        # Slab k: t = lo/l_k .. hi/l_k with lo, hi = -+s_k - o_k. Scaling row k by 1/lo gives
        # t_lo = 1/(l_k/lo) directly and t_hi = (hi/lo) t_lo: one mul less per axis. |lo| is
        # kept >= _LO_MIN (the origin on a face plane) so that nothing overflows.
        r = []
        for k in range(3):
            lo, hi = -gs[:, k] - ol[k], gs[:, k] - ol[k]
            lo = jnp.where(jnp.abs(lo) < _LO_MIN, -_LO_MIN, lo)
            il = 1.0 / lo
            r += [M[k][0] * il, M[k][1] * il, M[k][2] * il, hi * il]
        rows[G.BOX] = r
    if G.CAPSULE in present:
        rad, h = gs[:, 0], gs[:, 1]
        ox, oy, oz = ol
        rad2 = ox * ox + oy * oy
        past = jnp.maximum(jnp.abs(oz) - h, 0.0)
        sigma = jnp.where(rad2 + past * past < rad * rad, 1.0, -1.0)  # inside: see the exit
        rows[G.CAPSULE] = [M[k][m] for k in range(3) for m in range(3)] + [
            ox, oy, oz, h, rad * rad, sigma, oz - h, oz + h]
    if G.SPHERE in present:  # b = (o - p) . (Rc c) = (Rc^T (o - p)) . c
        rad = gs[:, 0]
        inside = dif[0] * dif[0] + dif[1] * dif[1] + dif[2] * dif[2] < rad * rad
        rows[G.SPHERE] = [sum(Rc[n][k] * dif[n] for n in range(3)) for k in range(3)] + [
            rad * rad, jnp.where(inside, 1.0, -1.0)]
    tarr = np.asarray(types)
    zero = jnp.zeros_like(ol[0])
    cols = []
    for j in range(STRIDE):
        v = zero
        for t, rs in rows.items():
            assert len(rs) == PARAMS[t]
            if j < len(rs):
                v = jnp.where(tarr == t, rs[j], v) if len(rows) > 1 else rs[j]
        cols.append(v.astype(jnp.float32))
    return jnp.stack(cols, -1).reshape(-1)


# ----------------------------------------------------------------------------- per pixel


def _bits(s):
    return lax.bitcast_convert_type(s.astype(jnp.float32), jnp.uint32)


def _cast_pixels(geom_types, p, x, z, nrm, inv, smax, max_range):
    """The per-pixel kernel: range [...] for pixels (x, z) given per-drone scalars p [K].

    Elementwise only; every intermediate has the pixel shape. See the module docstring.
    """
    best = _bits(smax)

    def aff(a, b, c):  # (a, b, c) . (x, 1, z): two FMAs
        return a * x + b + c * z

    for g, t in enumerate(_check_types(geom_types)):
        i = g * STRIDE
        if t == G.PLANE:
            a, b, c, h = (p[i + k] for k in range(4))
            s = h / aff(a, b, c)
            best = jnp.minimum(best, _bits(s))
        elif t == G.BOX:
            tn = tf = None
            for k in range(3):
                a, b, c, ratio = (p[i + 4 * k + m] for m in range(4))
                t0 = 1.0 / aff(a, b, c)  # lo / l_k
                t1 = ratio * t0  # hi / l_k
                n, f = jnp.minimum(t0, t1), jnp.maximum(t0, t1)
                tn = n if tn is None else jnp.maximum(tn, n)
                tf = f if tf is None else jnp.minimum(tf, f)
            s = jnp.where(tn >= 0, tn, tf)  # entry, or the exit from inside
            s = jnp.where(tn <= tf, s, -1.0)
            best = jnp.minimum(best, _bits(s))
        elif t == G.CAPSULE:
            # Discriminants in Lagrange form (|o|^2 |l|^2 - (o.l)^2 = |o x l|^2): no
            # cancellation of two large squares at grazing incidence in float32.
            (m00, m01, m02, m10, m11, m12, m20, m21, m22,
             ox, oy, oz, h, r2, sigma, dzt, dzb) = (p[i + k] for k in range(17))
            lx, ly, lz = aff(m00, m01, m02), aff(m10, m11, m12), aff(m20, m21, m22)
            a0 = lx * lx + ly * ly
            a = jnp.maximum(a0, _TINY)
            b = ox * lx + oy * ly
            cz = ox * ly - oy * lx
            disc = a * r2 - cz * cz  # infinite cylinder
            num = sigma * jnp.sqrt(jnp.maximum(disc, 0.0)) - b  # cylinder root = num / a
            wz = a * oz + num * lz  # a * (height of the root): no second use of the division
            body = jnp.abs(wz) <= h * a
            dz = jnp.where(wz > 0, dzt, dzb)  # the end sphere past which the cylinder root lies
            b2 = b + dz * lz
            cx = oy * lz - dz * ly
            cy = dz * lx - ox * lz
            n2 = a0 + lz * lz
            disc2 = n2 * r2 - (cx * cx + cy * cy + cz * cz)
            scap = (sigma * jnp.sqrt(jnp.maximum(disc2, 0.0)) - b2) * (inv * inv)
            s = jnp.where(body, num / a, scap)
            s = jnp.where((disc >= 0) & (body | (disc2 >= 0)), s, -1.0)
            best = jnp.minimum(best, _bits(s))
        elif t == G.SPHERE:
            e0, e1, e2, r2, sigma = (p[i + k] for k in range(5))
            b = aff(e0, e1, e2)  # f . c, f = Rc^T (o - centre)
            cx, cy, cz = e1 * z - e2, e2 * x - e0 * z, e0 - e1 * x  # f x c
            i2 = inv * inv
            disc = r2 - (cx * cx + cy * cy + cz * cz) * i2  # r^2 - |f x d|^2, d = c / |c|
            s = (sigma * jnp.sqrt(jnp.maximum(disc, 0.0)) * nrm - b) * i2
            s = jnp.where(disc >= 0, s, -1.0)
            best = jnp.minimum(best, _bits(s))
    s = lax.bitcast_convert_type(best, jnp.float32)
    return jnp.minimum(s * nrm, jnp.float32(max_range))


_FREE = {"slice", "squeeze", "bitcast_convert_type", "broadcast_in_dim", "convert_element_type",
         "reshape", "copy", "copy_p"}


def kernel_op_counts(geom_types) -> dict:
    """Static cost of the per-pixel kernel, per ray, counted on its jaxpr.

    ops: elementwise jnp ops (add, mul, min, select, compare, div, sqrt, ...; slices and
    bitcasts are free); fma: mul -> add/sub pairs a GPU compiler contracts into one FMA;
    instr = ops - fma; div, sqrt: how many of the ops are divisions and square roots (each
    one MUFU op plus a few FMA-pipe instructions on NVIDIA GPUs); flops = ops + fma (an FMA
    is 2 flops).
    """
    types = _check_types(geom_types)
    K = STRIDE * len(types)
    f32 = jax.ShapeDtypeStruct((), jnp.float32)
    jaxpr = jax.make_jaxpr(lambda p, *t: _cast_pixels(types, p, *t, 1.0))(
        jax.ShapeDtypeStruct((K,), jnp.float32), *[f32] * 5)
    counts = {"ops": 0, "fma": 0, "div": 0, "sqrt": 0}

    def walk(jx):
        users = {}
        for e in jx.eqns:
            for v in e.invars:
                if not isinstance(v, _Literal):
                    users[v] = users.get(v, 0) + 1
        producer = {o: e for e in jx.eqns for o in e.outvars}
        for e in jx.eqns:
            name = e.primitive.name
            sub = e.params.get("jaxpr")
            if sub is not None:
                walk(getattr(sub, "jaxpr", sub))
                continue
            if name in _FREE:
                continue
            counts["ops"] += 1
            counts["div"] += name == "div"
            counts["sqrt"] += name == "sqrt"
            if name in ("add", "sub"):
                for v in e.invars:
                    pe = producer.get(v) if not isinstance(v, _Literal) else None
                    if pe is not None and pe.primitive.name == "mul" and users.get(v) == 1:
                        counts["fma"] += 1
                        break

    walk(jaxpr.jaxpr)
    counts["instr"] = counts["ops"] - counts["fma"]
    counts["flops"] = counts["ops"] + counts["fma"]
    return counts


def render_depth(world, layout, pos, quat, camera: Camera = DEFAULT_CAMERA):
    """Depth image float32 [H, W]: range along each pixel's ray, clamped to max_range.

    world: a compiled `scene.World` (static); layout: its `Layout` (nominal or sampled);
    pos [3], quat [4] (w first): the drone body pose in the world frame. One drone: vmap over
    drones (and layouts). Intersects the static geoms only (never the drone itself).
    """
    types = tuple(int(t) for t in world.geom_types)
    p = _drone_params(types, layout, pos, quat, camera)
    p = lax.optimization_barrier(p)
    tb = _tables32(camera)
    return _cast_pixels(types, p, *(jnp.asarray(tb[k]) for k in ("x", "z", "nrm", "inv", "smax")),
                        camera.max_range)


def to_grayscale(depth, max_range):
    """uint8 image round(255 (1 - depth / max_range)): near bright, max_range (and misses) 0."""
    v = jnp.round(255.0 * (1.0 - jnp.asarray(depth, jnp.float32) / jnp.float32(max_range)))
    return jnp.clip(v, 0.0, 255.0).astype(jnp.uint8)


def render_gray(world, layout, pos, quat, camera: Camera = DEFAULT_CAMERA):
    """`to_grayscale(render_depth(...), camera.max_range)`; under jit both are one kernel."""
    return to_grayscale(render_depth(world, layout, pos, quat, camera), camera.max_range)


# ----------------------------------------------------------------------------- mjx baseline


@functools.lru_cache(maxsize=16)
def _mjx_data0(world):
    # Cached across calls, so it must be concrete even when first reached inside a trace
    # (a traced value cached here leaks into the next jit: UnexpectedTracerError).
    with jax.ensure_compile_time_eval():
        return mjx.make_data(world.mjx_model)


def _rotate(q, v):
    """Rotate v [..., 3] by the unit quaternion q [4], elementwise."""
    q = q / jnp.sqrt(jnp.sum(q * q))
    return G.quat_rotate(jnp.broadcast_to(q, v.shape[:-1] + (4,)), v)


def render_depth_mjx(world, layout, pos, quat, camera: Camera = DEFAULT_CAMERA, *,
                     mjx_model=None, mjx_data=None):
    """The same depth image through `mjx.ray`, vmapped over pixels (the speed baseline).

    Geom frames come from the layout (static geoms live in the world body); the drone's body
    is excluded. `mjx_model` / `mjx_data` default to `world.mjx_model` and a fresh
    `mjx.make_data` (pass them to keep them jit arguments rather than constants). `mjx.ray`
    maps rays with matmuls, so on GPUs it carries their reduced float32 precision.
    """
    pos = jnp.asarray(pos, jnp.float32)
    quat = jnp.asarray(quat, jnp.float32)
    m = world.model_for(layout, world.mjx_model if mjx_model is None else mjx_model)
    d = _mjx_data0(world) if mjx_data is None else mjx_data
    n = world.num_geoms
    gq = layout.geom_quat / jnp.linalg.norm(layout.geom_quat, axis=-1, keepdims=True)
    eye = jnp.eye(3, dtype=jnp.float32)
    gmat = jnp.stack([G.quat_rotate(gq, jnp.broadcast_to(eye[k], (n, 3))) for k in range(3)], -1)
    xpos = d.geom_xpos.at[:n].set(layout.geom_pos).at[n:].set(pos)
    xmat = d.geom_xmat.at[:n].set(gmat)
    d = d.replace(geom_xpos=xpos, geom_xmat=xmat)
    origin = pos + _rotate(quat, jnp.asarray(camera.mount_pos, jnp.float32))
    dirs = _rotate(quat, jnp.asarray(pixel_dirs(camera)).reshape(-1, 3))
    dist, _ = jax.vmap(lambda v: mjx.ray(m, d, origin, v, bodyexclude=world.drone_body))(dirs)
    R = jnp.float32(camera.max_range)
    dist = jnp.where((dist < 0) | (dist > R), R, dist)
    return dist.reshape(camera.shape).astype(jnp.float32)


# ----------------------------------------------------------------------------- poses


def _euler_quat_np(yaw, pitch, roll) -> np.ndarray:
    """q = Rz(yaw) Rx(pitch) Ry(roll) (body x right, y forward, z up), w first, float64."""
    def ax(axis, a):
        q = np.zeros(a.shape + (4,))
        q[..., 0] = np.cos(a / 2)
        q[..., 1 + axis] = np.sin(a / 2)
        return q

    def mul(a, b):
        aw, ax_, ay, az = np.moveaxis(a, -1, 0)
        bw, bx, by, bz = np.moveaxis(b, -1, 0)
        return np.stack([
            aw * bw - ax_ * bx - ay * by - az * bz,
            aw * bx + ax_ * bw + ay * bz - az * by,
            aw * by - ax_ * bz + ay * bw + az * bx,
            aw * bz + ax_ * by - ay * bx + az * bw,
        ], -1)

    return mul(mul(ax(2, yaw), ax(0, pitch)), ax(1, roll))


def sample_poses(world, layout, n: int, seed: int = 0, clearance: float = 0.3,
                 max_angle_deg: float = 30.0, y_range=None):
    """n random poses (pos [n, 3], quat [n, 4], float64) inside the corridor, every static geom
    (walls included) farther than `clearance` (by `World.sdf`), yaw/pitch/roll uniform in
    +-max_angle_deg. `layout` is one layout (unbatched)."""
    rng = np.random.default_rng(seed)
    lo, hi = (np.array(b, dtype=np.float64) for b in world.bounds)
    if y_range is not None:
        lo[1], hi[1] = y_range
    got = []
    total = 0
    for _ in range(1000):
        cand = rng.uniform(lo, hi, (max(64, 4 * n), 3))
        sd = np.asarray(world.sdf(layout, jnp.asarray(cand, jnp.float32)))
        ok = cand[np.min(sd, axis=-1) > clearance]
        got.append(ok)
        total += len(ok)
        if total >= n:
            break
    pos = np.concatenate(got)[:n]
    if len(pos) < n:
        raise ValueError(f"sample_poses: found only {len(pos)} free positions of {n}")
    a = np.radians(max_angle_deg)
    yaw, pitch, roll = rng.uniform(-a, a, (3, n))
    return pos, _euler_quat_np(yaw, pitch, roll)
