"""Training frames for the depth encoder, generated on the device (pure, jittable, vmappable).

    frames = make_frames(world, config)      # config: EncoderConfig
    batch = frames(jax.random.split(key, n)) # Frames(image, target, pos, quat, clearance, layout)

Every frame draws its own layout of the scene (`World.sample_layout`, so a family gives a
new corridor per frame) and a collision-free pose in it, and is rendered by the fused caster
exactly as `CorridorEnv.observe` renders the observation: `camera.render_depth` with the
config's camera section, then `camera.to_grayscale`. Nothing is stored on the host.

Poses, spread like a flying drone's: a position uniform in the corridor's section from the
back of the start's jitter box to the goal plane, and an attitude of yaw uniform in
+-max_yaw_deg (the PID holds the nose on +y) times a tilt about a uniformly drawn horizontal
axis, uniform up to max_tilt_deg (the PID's limit). A position is kept only if the drone's
sphere is clear of every geom (`inflate` below, then `clearance` > 0); the first clear one of
POSE_CANDIDATES draws is used, and where none is (all of them inside obstacles or within r
of one), the scene's start.

Collision target (Kulkarni & Alexis 2024, "deep collision encoder"): the depth at which the
drone's sphere, moved from the camera along each pixel's ray, first touches an obstacle.
That is the ray's hit on the obstacles inflated by the drone radius r (their Minkowski sum
with a ball of radius r). Kulkarni & Alexis build it in image space, from the depth image
alone; here the geometry is at hand, so it is built from the geometry: `inflate` grows every
geom of the layout by r and the same caster renders it again. For planes (walls, floor,
ceiling, moved inward by r), spheres and capsules (radius + r; the scenes' cylinders are
capsules) this is the Minkowski sum exactly. A box's is a box with rounded edges and
corners, which the caster has no primitive for; the box with half sizes + r contains it and
differs only within r of the box's edges (at a corner by up to (sqrt 3 - 1) r), so there
the target is conservative: nearer than the exact one, never farther. An image-space
construction (a min-filter of depth over each pixel's footprint of the radius) would be
approximate everywhere, and wrong at depth edges, where the ray passes beside an obstacle
that the footprint of a nearer or farther surface does not cover.

Every ray that hits an obstacle at depth d hits the inflated one at d - r or nearer (the
point r back along the ray lies within r of the hit); `tests/test_encoder.py` checks it.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxuav.encoder.model import EncoderConfig
from jaxuav.sim import camera as cam
from jaxuav.sim import geometry as G
from jaxuav.sim.scene import Layout, World

POSE_CANDIDATES = 16


class Frames(NamedTuple):
    """A batch of frames: image and target uint8 [n, H, W] (the camera's grayscale; the target
    is the image itself for target 'depth'), pos [n, 3], quat [n, 4] (w first), the drone
    sphere's clearance [n] (metres from its surface to the nearest geom, inflated boxes'
    corners counted as solid) and each frame's layout (a `Layout` batched over n)."""

    image: jax.Array
    target: jax.Array
    pos: jax.Array
    quat: jax.Array
    clearance: jax.Array
    layout: Layout


def inflate(world: World, layout: Layout, radius) -> Layout:
    """`layout` with every static geom grown by `radius`: planes moved along their normal
    (into the corridor), sphere and capsule radii + radius, box half sizes + radius (a
    superset of the exact Minkowski sum, see the module docstring). Pure; vmap over layouts."""
    types = np.asarray(world.geom_types)
    r = jnp.asarray(radius, jnp.float32)
    plane = jnp.asarray(types == G.PLANE)[:, None]
    normal = G.quat_rotate(layout.geom_quat / jnp.linalg.norm(layout.geom_quat, axis=-1, keepdims=True),
                           jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], jnp.float32), layout.geom_pos.shape))
    grow = np.zeros((len(types), 3), np.float32)
    grow[types == G.BOX] = 1.0
    grow[(types == G.SPHERE) | (types == G.CAPSULE), 0] = 1.0
    solid = jnp.asarray(types != G.PLANE)
    return layout.replace(
        geom_pos=jnp.where(plane, layout.geom_pos + r * normal, layout.geom_pos),
        geom_size=layout.geom_size + r * jnp.asarray(grow),
        geom_rbound=jnp.where(solid, layout.geom_rbound + r * math.sqrt(3.0), layout.geom_rbound),
        geom_aabb=layout.geom_aabb.at[:, 3:].add(jnp.where(solid[:, None], r, 0.0)),
    )


def collision_depth(world: World, layout: Layout, pos, quat, camera: cam.Camera, radius):
    """The collision target's depth, float32 [H, W]: `render_depth` of the inflated layout."""
    return cam.render_depth(world, inflate(world, layout, radius), pos, quat, camera)


def clearance(world: World, layout: Layout, points):
    """min over geoms of `World.sdf(layout, points)`, [...]: the same signed distances (the
    tests compare them), computed on [..., G] arrays with the geom's type picked by static masks
    instead of one expression per geom, which XLA compiles about 4x faster on a CPU (1.3 s
    against 5.1 s for the 8 geoms of a small scene, inflated). Elementwise, no matmul (TF32 on
    GPUs, `geometry`)."""
    types = np.asarray(world.geom_types)
    q = layout.geom_quat / jnp.linalg.norm(layout.geom_quat, axis=-1, keepdims=True)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    rows = [  # R^T: row k = local axis k in world coordinates, [G, 3] each
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], -1),
        jnp.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], -1),
        jnp.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], -1),
    ]
    d = jnp.asarray(points, jnp.float32)[..., None, :] - layout.geom_pos  # [..., G, 3]
    lx, ly, lz = (jnp.sum(d * r, axis=-1) for r in rows)  # local coordinates [..., G]
    s = layout.geom_size
    ax, ay, az = jnp.abs(lx) - s[:, 0], jnp.abs(ly) - s[:, 1], jnp.abs(lz) - s[:, 2]
    box = (jnp.sqrt(jnp.maximum(ax, 0) ** 2 + jnp.maximum(ay, 0) ** 2 + jnp.maximum(az, 0) ** 2)
           + jnp.minimum(jnp.maximum(jnp.maximum(ax, ay), az), 0.0))
    sphere = jnp.sqrt(lx * lx + ly * ly + lz * lz) - s[:, 0]
    cz = lz - jnp.clip(lz, -s[:, 1], s[:, 1])
    capsule = jnp.sqrt(lx * lx + ly * ly + cz * cz) - s[:, 0]
    sdf = jnp.where(types == G.PLANE, lz, jnp.where(types == G.SPHERE, sphere,
                                                    jnp.where(types == G.CAPSULE, capsule, box)))
    return jnp.min(sdf, axis=-1)


def _axis_angle(axis, angle):
    half = 0.5 * angle
    return jnp.concatenate([jnp.cos(half)[None], jnp.sin(half) * axis])


def sample_pose(world: World, layout: Layout, key, config: EncoderConfig):
    """(pos [3], quat [4], clearance) of one drone pose in `layout` (module docstring: Poses)."""
    c = world.corridor
    r = config.drone_radius
    # One draw for everything: each random call costs its own hash rounds in the compiled program.
    u = jax.random.uniform(key, (3 * POSE_CANDIDATES + 3,))
    lo = jnp.array([-c.width / 2 + r, c.start[1] - c.start_jitter[1], r], jnp.float32)
    hi = jnp.array([c.width / 2 - r, c.goal_y, c.height - r], jnp.float32)
    cand = lo + (hi - lo) * u[: 3 * POSE_CANDIDATES].reshape(POSE_CANDIDATES, 3)
    grown = inflate(world, layout, r)
    start = jnp.asarray(c.start, jnp.float32)
    clear = clearance(world, grown, jnp.concatenate([cand, start[None]]))
    ok = clear[:-1] > 0.0
    pick = jnp.where(jnp.any(ok), jnp.argmax(ok), POSE_CANDIDATES)
    pos = jnp.concatenate([cand, start[None]])[pick]
    yaw = (2.0 * u[-3] - 1.0) * math.radians(config.max_yaw_deg)
    phi = u[-2] * (2 * math.pi)
    tilt = u[-1] * math.radians(config.max_tilt_deg)
    q_yaw = _axis_angle(jnp.array([0.0, 0.0, 1.0]), yaw)
    q_tilt = _axis_angle(jnp.stack([jnp.cos(phi), jnp.sin(phi), jnp.float32(0.0)]), tilt)
    return pos, G.quat_mul(q_yaw, q_tilt), clear[pick]


def make_frames(world: World, config: EncoderConfig) -> Callable:
    """frames(keys [n]) -> Frames of n frames, each with the layout and pose of its own key."""
    camera = config.camera

    def one(key):
        k_layout, k_pose = jax.random.split(key)
        layout = world.sample_layout(k_layout)
        pos, quat, clear = sample_pose(world, layout, k_pose, config)
        image = cam.to_grayscale(cam.render_depth(world, layout, pos, quat, camera), camera.max_range)
        if config.target == "collision":
            depth = collision_depth(world, layout, pos, quat, camera, config.drone_radius)
            target = cam.to_grayscale(depth, camera.max_range)
        else:
            target = image
        return Frames(image, target, pos, quat, clear, layout)

    def frames(keys) -> Frames:
        return jax.vmap(one)(keys)

    return frames
