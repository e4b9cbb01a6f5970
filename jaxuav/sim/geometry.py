"""Quaternion helpers and signed distances to the world's primitives.

Everything here is elementwise `jnp` (no `@`/einsum): on GPUs XLA runs float32 matmuls on
TF32 units by default (10-bit mantissa, ~1e-3 relative), enough to move a grazing ray's hit
by metres (`mjx.ray` on the GPU, docs/results.md), so geometry never goes through a
matrix unit.

Quaternions are (w, x, y, z), MuJoCo's order. Geom types are MuJoCo's `mjtGeom` integers.
"""

from __future__ import annotations

import jax.numpy as jnp
import mujoco

PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
BOX = int(mujoco.mjtGeom.mjGEOM_BOX)

TYPE_NAMES = {PLANE: "plane", SPHERE: "sphere", CAPSULE: "capsule", BOX: "box"}


def quat_mul(a, b):
    """Hamilton product a * b of (w, x, y, z) quaternions, broadcasting over leading axes."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q, xp=jnp):
    return q * xp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_rotate(q, v, xp=jnp):
    """Rotate v by unit quaternion q: v + 2w (u x v) + 2 u x (u x v)."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * xp.cross(u, v)
    return v + w * t + xp.cross(u, t)


def cos_tilt(q):
    """World-z component of body z for a unit quaternion (w first): the cosine of the tilt."""
    x, y = q[..., 1], q[..., 2]
    return 1.0 - 2.0 * (x * x + y * y)


def quat_rotate_inv(q, v, xp=jnp):
    return quat_rotate(quat_conj(q, xp), v, xp)


def axis_angle_quat(axis, angle):
    axis = jnp.asarray(axis, dtype=jnp.float32)
    half = 0.5 * jnp.asarray(angle, dtype=jnp.float32)
    return jnp.concatenate([jnp.cos(half)[..., None], jnp.sin(half)[..., None] * axis], axis=-1)


def euler_xyz_quat(euler):
    """Quaternion of intrinsic x-y-z Euler angles (radians), MuJoCo's default eulerseq "xyz"."""
    e = jnp.asarray(euler, dtype=jnp.float32)
    qx = axis_angle_quat(jnp.array([1.0, 0.0, 0.0]), e[..., 0])
    qy = axis_angle_quat(jnp.array([0.0, 1.0, 0.0]), e[..., 1])
    qz = axis_angle_quat(jnp.array([0.0, 0.0, 1.0]), e[..., 2])
    return quat_mul(quat_mul(qx, qy), qz)


def quat_from_z(direction):
    """Unit quaternion rotating +z onto `direction` (the local axis of a MuJoCo capsule)."""
    d = direction / jnp.linalg.norm(direction, axis=-1, keepdims=True)
    z = jnp.array([0.0, 0.0, 1.0], dtype=d.dtype)
    # Half-way quaternion (1 + z.d, z x d), normalised; the antiparallel case turns about x.
    w = 1.0 + d[..., 2]
    xyz = jnp.cross(jnp.broadcast_to(z, d.shape), d)
    q = jnp.concatenate([w[..., None], xyz], axis=-1)
    flip = jnp.broadcast_to(jnp.array([0.0, 1.0, 0.0, 0.0], dtype=d.dtype), q.shape)
    q = jnp.where((w < 1e-6)[..., None], flip, q)
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def quat_to_euler(q):
    """Roll, pitch, yaw (x, y, z; radians) of a (w, x, y, z) quaternion, as in paper eq. 4."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw], axis=-1)


def body_euler(q):
    """Roll, pitch, yaw (radians) of a drone whose nose is body +y (this project's frame).

    Aviation angles with AirSim's signs (its NED body frame), for comparison with the
    paper's attitude plots: roll about the nose axis (body y, positive right wing down),
    pitch about the right wing (body x, positive nose up), yaw about the vertical (0 facing
    +y, positive turning right, i.e. clockwise seen from above). The quaternion is
    re-expressed in a forward-left-up frame (forward = y, left = -x, up = z), decomposed
    with paper eq. 4, and pitch and yaw negated (FLU's are positive nose down and left).
    """
    flu = jnp.stack([q[..., 0], q[..., 2], -q[..., 1], q[..., 3]], axis=-1)
    roll, pitch_down, yaw_left = jnp.moveaxis(quat_to_euler(flu), -1, 0)
    return jnp.stack([roll, -pitch_down, -yaw_left], axis=-1)


def geom_sdf(geom_type: int, pos, quat, size, p, xp=jnp):
    """Signed distance from points p [..., 3] to one primitive (negative inside).

    `geom_type` is static. A plane is MuJoCo's: the half-space below its local z = 0 is solid.
    Exact for planes, spheres, capsules and boxes, which is what lets the environment detect
    a sphere drone's collision as `sdf < radius` (the test compares it with `mj_collision`).
    `xp=numpy` computes the same on the host, without a dispatch per operation (the scene's
    path check evaluates it on grids of varying shape at load time).
    """
    q = quat_rotate_inv(quat, p - pos, xp)
    if geom_type == PLANE:
        return q[..., 2]
    if geom_type == SPHERE:
        return xp.linalg.norm(q, axis=-1) - size[0]
    if geom_type == CAPSULE:
        h = size[1]
        on_axis = xp.stack(
            [xp.zeros_like(q[..., 2]), xp.zeros_like(q[..., 2]), xp.clip(q[..., 2], -h, h)],
            axis=-1,
        )
        return xp.linalg.norm(q - on_axis, axis=-1) - size[0]
    if geom_type == BOX:
        d = xp.abs(q) - size
        outside = xp.linalg.norm(xp.maximum(d, 0.0), axis=-1)
        inside = xp.minimum(xp.max(d, axis=-1), 0.0)
        return outside + inside
    raise ValueError(f"geom type {geom_type} has no signed distance here")


def sdf_all(geom_types, geom_pos, geom_quat, geom_size, p):
    """Signed distances [..., G] from p [..., 3] to every static geom (types static)."""
    return jnp.stack(
        [
            geom_sdf(t, geom_pos[i], geom_quat[i], geom_size[i], p)
            for i, t in enumerate(geom_types)
        ],
        axis=-1,
    )
