"""Depth camera: against MuJoCo's C ray caster (`mj_ray` / `mj_multiRay`), grayscale mapping,
shapes and dtypes, vmap over drones and over the layouts of a family, the mjx.ray baseline."""

from __future__ import annotations

import functools
import textwrap

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxuav.sim import camera as C
from jaxuav.sim import geometry as G
from jaxuav.sim import scene

CAM = C.Camera(36, 64)
N_POSES = 50
TOL = 1e-3  # metres
MIN_FRAC = 0.999


@functools.lru_cache(maxsize=None)
def world(name):
    return scene.load_world(scene.scene_path(name))


@functools.lru_cache(maxsize=None)
def renderer(w, cam=CAM, batched_layout=False):
    """One jitted call for a batch of poses (and layouts, if batched_layout)."""
    f = lambda lay, p, q: C.render_depth(w, lay, p, q, cam)  # noqa: E731
    return jax.jit(jax.vmap(f, in_axes=(0 if batched_layout else None, 0, 0)))


def reference(mj_model, drone_body, pos, quat, cam=CAM):
    """mj_multiRay (MuJoCo C, float64), bodyexclude = drone body, flg_static = 1 -> (dist, geom id)."""
    d = mujoco.MjData(mj_model)
    mujoco.mj_kinematics(mj_model, d)
    dirs = C.pixel_dirs(cam, np.float64).reshape(-1, 3)
    dists, gids = [], []
    for p, q in zip(np.asarray(pos, np.float64), np.asarray(quat, np.float64)):
        R = C._quat_mat_np(q / np.linalg.norm(q))
        vec = (dirs @ R.T).reshape(-1)  # numpy float64
        o = p + R @ np.asarray(cam.mount_pos)
        gid = np.zeros(len(dirs), np.int32)
        dist = np.zeros(len(dirs))
        mujoco.mj_multiRay(mj_model, d, o, vec, None, 1, drone_body, gid, dist, None, len(dirs), 1e10)
        dists.append(dist.reshape(cam.shape))
        gids.append(gid.reshape(cam.shape))
    return np.stack(dists), np.stack(gids)


def compare(depth, ref, max_range):
    """(fraction of pixels agreeing, max |error| where both hit, number of hit/miss flips)."""
    depth = np.asarray(depth, np.float64)
    ref_hit = (ref >= 0) & (ref < max_range)
    ref_depth = np.where(ref_hit, ref, max_range)
    hit = depth < max_range
    err = np.abs(depth - ref_depth)
    agree = (hit == ref_hit) & (err <= TOL)
    both = hit & ref_hit
    return agree.mean(), (err[both].max() if both.any() else 0.0), int((hit != ref_hit).sum())


def check(depth, ref, max_range=CAM.max_range, min_frac=MIN_FRAC):
    depth = np.asarray(depth)
    assert depth.dtype == np.float32
    assert not np.isnan(depth).any()
    assert depth.min() >= 0 and depth.max() <= max_range
    frac, maxerr, flips = compare(depth, ref, max_range)
    assert frac >= min_frac, (frac, maxerr, flips)
    return frac, maxerr, flips


@functools.lru_cache(maxsize=None)
def _family_layouts(w):
    return jax.jit(jax.vmap(w.sample_layout))(jax.random.split(jax.random.PRNGKey(0), 8))


def sample_layouts(w, first, n):
    """n layouts of a family (one compiled sampling for the whole module)."""
    return jax.tree.map(lambda v: v[first:first + n], _family_layouts(w))


def f32(*xs):
    return tuple(jnp.asarray(x, jnp.float32) for x in xs)


# ----------------------------------------------------------------------------- spec, tables


def test_camera_defaults_and_pixel_dirs():
    cam = C.Camera()
    assert (cam.height, cam.width, cam.fov_deg, cam.max_range) == (144, 256, 90.0, 20.0)
    assert cam.mount_pos == (0.0, 0.0, 0.0) and cam.mount_quat == (1.0, 0.0, 0.0, 0.0)
    assert hash(cam) == hash(C.Camera())
    d = C.pixel_dirs(cam)
    assert d.shape == (144, 256, 3) and d.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-6)
    assert np.all(d[..., 1] > 0)  # forward is body +y
    assert d[0, 128, 2] > 0 and d[-1, 128, 2] < 0  # row 0 is the top
    assert d[72, 0, 0] < 0 and d[72, -1, 0] > 0  # column 0 is the left
    # horizontal field of view: outer pixel edges at +-45 degrees
    x, _ = C.pixel_grid(cam)
    half_pixel = 0.5 / cam.focal
    np.testing.assert_allclose(np.degrees(np.arctan(x[-1] + half_pixel)), 45.0, atol=1e-9)
    np.testing.assert_allclose(cam.vfov_deg, 2 * np.degrees(np.arctan(72 / 128)))
    # a mount rotated -90 degrees about z looks along body +x
    s = np.sqrt(0.5)
    side = C.Camera(9, 9, mount_quat=(s, 0.0, 0.0, -s))
    np.testing.assert_allclose(C.pixel_dirs(side)[4, 4], [1.0, 0.0, 0.0], atol=1e-6)
    with pytest.raises(ValueError):
        C.Camera(0, 4)
    with pytest.raises(ValueError):
        C.Camera(fov_deg=180)


def test_grayscale_mapping():
    R = 20.0
    depth = jnp.array([[0.0, R, R / 2, R * (1 - 200 / 255)], [R / 255, 5.0, 30.0, -1.0]], jnp.float32)
    g = np.asarray(jax.jit(C.to_grayscale, static_argnums=1)(depth, R))
    assert g.dtype == np.uint8 and g.shape == (2, 4)
    expected = np.clip(np.round(255 * (1 - np.asarray(depth, np.float64) / R)), 0, 255)
    np.testing.assert_array_equal(g, expected.astype(np.uint8))
    assert g[0, 0] == 255 and g[0, 1] == 0 and g[0, 3] == 200 and g[1, 0] == 254
    assert g[1, 2] == 0 and g[1, 3] == 255  # clipped
    # near is bright: monotone non-increasing in depth
    ramp = np.asarray(C.to_grayscale(jnp.linspace(0, R, 1001), R)).astype(int)
    assert np.all(np.diff(ramp) <= 0)


def test_shapes_jit_vmap_and_gray():
    w = world("env1")
    cam = C.Camera(2, 3)
    pos, quat = C.sample_poses(w, w.nominal, N_POSES, seed=0)
    shp = jax.eval_shape(jax.vmap(lambda p, q: C.render_gray(w, w.nominal, p, q, CAM)), *f32(pos, quat))
    assert shp.shape == (N_POSES, 36, 64) and shp.dtype == jnp.uint8
    shp = jax.eval_shape(jax.vmap(lambda p, q: C.render_depth(w, w.nominal, p, q, CAM)), *f32(pos, quat))
    assert shp.shape == (N_POSES, 36, 64) and shp.dtype == jnp.float32
    depth = renderer(w)(w.nominal, *f32(pos, quat))
    gray = jax.jit(C.to_grayscale, static_argnums=1)(depth, CAM.max_range)
    assert gray.shape == (N_POSES, 36, 64) and gray.dtype == jnp.uint8
    one = jax.eval_shape(lambda p, q: C.render_gray(w, w.nominal, p, q, cam), *f32(pos[0], quat[0]))
    assert one.shape == (2, 3) and one.dtype == jnp.uint8


# ----------------------------------------------------------------------------- vs mj_ray


def test_multiray_is_mj_ray():
    """The reference helper (mj_multiRay) gives what mj_ray gives, ray by ray."""
    w = world("env3")
    cam = C.Camera(6, 8)
    pos, quat = C.sample_poses(w, w.nominal, 3, seed=5)
    dist, gid = reference(w.mj_model, w.drone_body, pos, quat, cam)
    d = mujoco.MjData(w.mj_model)
    mujoco.mj_kinematics(w.mj_model, d)
    dirs = C.pixel_dirs(cam, np.float64).reshape(-1, 3)
    one = np.zeros(1, np.int32)
    for k in range(len(pos)):
        R = C._quat_mat_np(quat[k])
        for i, v in enumerate(dirs @ R.T):
            x = mujoco.mj_ray(w.mj_model, d, pos[k], v, None, 1, w.drone_body, one)
            assert x == pytest.approx(dist[k].reshape(-1)[i], abs=1e-12)
            assert one[0] == gid[k].reshape(-1)[i]


@pytest.mark.parametrize("name", ["env1", "env2", "env3"])
def test_matches_mj_ray_paper_scenes(name):
    w = world(name)
    pos, quat = C.sample_poses(w, w.nominal, N_POSES, seed=1)
    sd = np.asarray(w.sdf(w.nominal, jnp.asarray(pos, jnp.float32)))
    assert sd.min() > 0.3
    depth = renderer(w)(w.nominal, *f32(pos, quat))
    ref, gid = reference(w.mj_model, w.drone_body, pos, quat)
    check(depth, ref)
    # every geom type the scene has is actually seen
    seen = {int(w.mj_model.geom_type[g]) for g in np.unique(gid[gid >= 0])}
    assert seen == set(w.geom_types)


COMMON_POSE = (np.array([0.0, 2.0, 1.5]), np.array([1.0, 0.0, 0.0, 0.0]))


@pytest.mark.slow
def test_matches_mj_ray_random_family_layouts():
    """random.toml: 3 sampled layouts x 50 poses, vmapped over (layout, pose) in one call;
    the same pose in different layouts gives different images."""
    w = world("random")
    layouts = sample_layouts(w, 0, 3)
    pos, quat, lays, refs = [], [], [], []
    for k in range(3):
        lay = jax.tree.map(lambda v: v[k], layouts)
        p, q = C.sample_poses(w, lay, N_POSES, seed=10 + k)
        p[0], q[0] = COMMON_POSE  # the same pose in every layout
        refs.append(reference(w.mj_model_for(lay), w.drone_body, p, q)[0])
        pos.append(p)
        quat.append(q)
        lays.append(jax.tree.map(lambda v: jnp.broadcast_to(v, (N_POSES,) + v.shape), lay))
    lay_b = jax.tree.map(lambda *v: jnp.concatenate(v), *lays)
    depth = renderer(w, CAM, True)(lay_b, *f32(np.concatenate(pos), np.concatenate(quat)))
    check(depth, np.concatenate(refs))
    # different layouts, same pose: different images
    first = np.asarray(depth)[::N_POSES]
    for a in range(3):
        for b in range(a + 1, 3):
            assert np.abs(first[a] - first[b]).max() > 0.1, (a, b)


def _rotated_layout(w, seed):
    """The nominal layout with every box and capsule turned by a random rotation."""
    rng = np.random.default_rng(seed)
    q = np.asarray(w.nominal.geom_quat).copy()
    for g, t in enumerate(w.geom_types):
        if t in (G.BOX, G.CAPSULE):
            r = rng.normal(size=4)
            q[g] = r / np.linalg.norm(r)
    return w.nominal.replace(geom_quat=jnp.asarray(q, jnp.float32))


def test_matches_mj_ray_rotated_boxes_and_capsules():
    w = world("env3")
    lay = _rotated_layout(w, 3)
    pos, quat = C.sample_poses(w, lay, N_POSES, seed=4)
    depth = renderer(w)(lay, *f32(pos, quat))  # same compiled kernel as the nominal layout
    ref, gid = reference(w.mj_model_for(lay), w.drone_body, pos, quat)
    check(depth, ref)
    assert (gid >= 5).mean() > 0.05  # obstacles are in view


PRIMITIVES = textwrap.dedent("""
    name = "primitives"
    [corridor]
    length = 30.0
    width = 4.0
    height = 3.0
    goal_y = 25.0
    start = [0.0, 0.0, 1.0]
    [[obstacle]]
    kind = "box"
    pos = [0.5, 6.0, 1.2]
    size = [1.0, 0.6, 1.4]
    euler = [0.4, -0.3, 0.7]
    [[obstacle]]
    kind = "capsule"
    from = [-1.5, 10.0, 0.5]
    to = [1.0, 12.0, 2.5]
    radius = 0.35
    [[obstacle]]
    kind = "sphere"
    pos = [-0.8, 15.0, 1.5]
    radius = 0.7
    [[obstacle]]
    kind = "inclined_cylinder"
    y = 19.0
    x0 = 2.0
    z0 = 0.2
    x1 = -2.0
    z1 = 2.6
    radius = 0.25
    [[obstacle]]
    kind = "cylinder"
    y = 22.0
    x = 1.0
    radius = 0.4
""")


def test_matches_mj_ray_raw_primitives(tmp_path):
    """A rotated raw box, an inclined capsule, a sphere, inclined and vertical cylinders."""
    path = tmp_path / "primitives.toml"
    path.write_text(PRIMITIVES)
    w = scene.load_world(path)
    assert {G.PLANE, G.BOX, G.CAPSULE, G.SPHERE} == set(w.geom_types)
    assert not np.allclose(np.asarray(w.nominal.geom_quat[5]), [1, 0, 0, 0])  # the box is turned
    pos, quat = C.sample_poses(w, w.nominal, N_POSES, seed=2)
    depth = renderer(w)(w.nominal, *f32(pos, quat))
    ref, gid = reference(w.mj_model, w.drone_body, pos, quat)
    check(depth, ref)
    for g in range(5, w.num_geoms):
        assert (gid == g).sum() > 20, f"geom {g} hardly seen"


@pytest.mark.slow
def test_matches_mj_ray_anywhere_inside_behind_and_any_attitude():
    """Poses anywhere, also inside obstacles (MuJoCo sees the exit) and outside the corridor
    behind its one-sided walls, with arbitrary attitudes; mount offset and rotation."""
    w = world("random")
    lay = jax.tree.map(lambda v: v[0], sample_layouts(w, 3, 1))
    cam = C.Camera(12, 20, fov_deg=100.0, max_range=15.0, mount_pos=(0.05, 0.1, -0.03),
                   mount_quat=(0.96, 0.2, 0.0, 0.1))
    rng = np.random.default_rng(0)
    lo, hi = (np.asarray(b) for b in w.bounds)
    pos = rng.uniform(lo - 1.0, hi + 1.0, (600, 3))
    quat = rng.normal(size=(600, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    sd = np.asarray(w.sdf(lay, jnp.asarray(pos, jnp.float32)))
    assert (sd[:, 5:].min(-1) < 0).sum() >= 5  # some origins inside obstacles
    assert (sd[:, :5].min(-1) < 0).sum() >= 50  # some behind a wall
    depth = renderer(w, cam)(lay, *f32(pos, quat))
    ref, _ = reference(w.mj_model_for(lay), w.drone_body, pos, quat, cam)
    check(depth, ref, cam.max_range)


def test_planes_are_one_sided():
    """Below the floor, looking up: the floor is not seen, the ceiling (whose front faces
    down) is, at the range the geometry gives."""
    w = world("env1")
    up = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])  # body +y -> world +z
    pos = np.array([[0.0, 10.0, -1.0]])
    # a batch of N_POSES (the compiled kernel of the other env1 tests)
    depth = np.asarray(renderer(w)(w.nominal, *f32(np.tile(pos, (N_POSES, 1)), np.tile(up, (N_POSES, 1)))))[0]
    dz = C.pixel_dirs(CAM, np.float64)[..., 1]  # world z component of each ray
    central = dz > 0.9  # these rays reach the ceiling before any side wall
    assert central.sum() > 50
    np.testing.assert_allclose(depth[central], (w.corridor.height + 1.0) / dz[central], atol=1e-4)
    ref, gid = reference(w.mj_model, w.drone_body, pos, up[None])
    assert np.all(gid[0][central] == 1)  # the ceiling, never the floor (geom 0)
    assert not np.any(gid == 0)
    check(depth[None], ref, min_frac=1.0)


# ----------------------------------------------------------------------------- layouts, mjx


def test_mjx_reference_renderer_agrees():
    w = world("env1")
    cam = CAM
    pos, quat = C.sample_poses(w, w.nominal, N_POSES, seed=3)
    ours = np.asarray(renderer(w, cam)(w.nominal, *f32(pos, quat)))[:4]
    pos, quat = pos[:4], quat[:4]
    f = jax.jit(jax.vmap(lambda p, q: C.render_depth_mjx(w, w.nominal, p, q, cam)))
    mjx_depth = np.asarray(f(*f32(pos, quat)))
    ref, _ = reference(w.mj_model, w.drone_body, pos, quat, cam)
    check(mjx_depth, ref, cam.max_range, min_frac=1.0)
    np.testing.assert_allclose(ours, mjx_depth, atol=1e-3)


def test_kernel_op_counts():
    """The static cost model the bench reports: per-type counts add up, boxes dominate env3."""
    per = {t: C.kernel_op_counts((t,))["ops"] - C.kernel_op_counts(())["ops"]
           for t in (G.PLANE, G.BOX, G.CAPSULE, G.SPHERE)}
    w = world("env3")
    c = C.kernel_op_counts(w.geom_types)
    assert c["ops"] == C.kernel_op_counts(())["ops"] + sum(per[t] for t in w.geom_types)
    assert c["div"] == sum({G.PLANE: 1, G.BOX: 3, G.CAPSULE: 1}.get(t, 0) for t in w.geom_types)
    assert per[G.BOX] <= 36 and per[G.PLANE] <= 8
