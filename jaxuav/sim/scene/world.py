"""Compiled corridors: `compile(scene)` -> `World` (MuJoCo model, MJX models, nominal layout,
metadata; `World.sample_layout` draws a family's layouts), its MJCF text, `load_world`, and
the check that a family's draws never put an obstacle on the start or close the corridor."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxuav.sim import geometry as G
from jaxuav.sim._mjx import mjx
from jaxuav.sim.quadrotor import Airframe
from jaxuav.sim.scene.layout import (EXPAND, NUM_WALLS, Layout, Prim, _expand_scene, _layout_from, on_host,
                                     to_default_device)
from jaxuav.sim.scene import pool as P
from jaxuav.sim.scene.parse import _start_corners, _validate, _where, load
from jaxuav.sim.scene.path import NO_PATH, closed_section
from jaxuav.sim.scene.schema import DEFAULT_DRONE_RADIUS, Corridor, Obstacle, Scene, SceneCostWarning, SceneError


# ----------------------------------------------------------------------------- family draws


# Compiling the vmapped `CorridorEnv.step` on the 2-core CPU, (static geoms, seconds): env1,
# and a corridor of 100 obstacles. Every signed distance and ray runs over every geom, so
# the time grows along the line through the two.
STEP_COMPILE_MEASURED = ((13, 21.7), (204, 86.6))
SHIPPED_GEOMS = 24  # the most static geoms of a shipped scene (env3)
COSTLY_GEOMS = 4 * SHIPPED_GEOMS  # well beyond what has been trained on: warned of

FAMILY_CHECK_LAYOUTS = 128
FAMILY_PATH_LAYOUTS = 8  # the first of those draws, as whole layouts, for the path check (0.03 s each)


def _draw(o: Obstacle, key) -> dict:
    """One uniform draw of an obstacle's fields within their ranges (fixed fields stay)."""
    p = {}
    for k, name in zip(jax.random.split(key, len(o.lo)), sorted(o.lo)):
        lo = jnp.asarray(o.lo[name], jnp.float32)
        hi = jnp.asarray(o.hi[name], jnp.float32)
        p[name] = lo + (hi - lo) * jax.random.uniform(k, lo.shape)
    return p


def step_compile_seconds(num_geoms: int) -> float:
    """About how long (s, on the 2-core CPU) compiling the environment's step takes."""
    (g0, s0), (g1, s1) = STEP_COMPILE_MEASURED
    return s0 + (s1 - s0) / (g1 - g0) * (num_geoms - g0)


def _warn_if_costly(world: "World") -> None:
    """Warn, in one line with the estimate, of a scene whose geom count makes its programs
    slow to compile and to run: training compiles several, each over every geom."""
    n = world.num_geoms
    if n > COSTLY_GEOMS:
        g0, s0 = STEP_COMPILE_MEASURED[0]
        est = step_compile_seconds(n)
        warnings.warn(
            f"{world.scene.path}: {n} static geoms ({world.num_obstacles} obstacles; the shipped scenes have at "
            f"most {SHIPPED_GEOMS}): compiling the environment's step takes about {est:.0f} s on a 2-core CPU, "
            f"{est / s0:.0f}x env1's, and every step's distances and rays cost about {n / g0:.0f}x env1's",
            SceneCostWarning, stacklevel=3)


def _drawn_obstacles(world: "World", near_start: bool = True) -> tuple[list[list[Prim]], np.ndarray]:
    """FAMILY_CHECK_LAYOUTS draws of each obstacle's ranges: per obstacle, its primitives with
    numpy arrays [FAMILY_CHECK_LAYOUTS, ...] (an obstacle without ranges repeats its nominal
    ones), and the near and far y of each draw, [FAMILY_CHECK_LAYOUTS, N, 2]. With
    `near_start`, refuse an obstacle that a draw puts on the start."""
    sc, c = world.scene, world.corridor
    corners = jnp.asarray(_start_corners(c), jnp.float32)
    rng = np.random.default_rng(0)
    drawn, ys = [], []
    for o in sc.obstacles:
        nominal = EXPAND[o.kind](o.nominal(), c)
        types = [q.type for q in nominal]
        ranged = sorted(k for k in o.lo if not np.array_equal(o.lo[k], o.hi[k]))
        if not ranged:
            drawn.append([Prim(q.type, *(np.broadcast_to(np.asarray(v), (FAMILY_CHECK_LAYOUTS,) + np.shape(v))
                                         for v in (q.pos, q.quat, q.size))) for q in nominal])
            ys.append(P.y_bounds(drawn[-1]))
            continue
        draws = {k: (o.lo[k] + (o.hi[k] - o.lo[k]) * rng.random((FAMILY_CHECK_LAYOUTS,) + np.shape(o.lo[k]))
                     ).astype(np.float32) for k in o.lo}

        def expand(p, o=o):
            prims = EXPAND[o.kind](p, c)
            near = jnp.min(jnp.stack([jnp.min(G.geom_sdf(q.type, q.pos, q.quat, q.size, corners)) for q in prims]))
            return near, [(q.pos, q.quat, q.size) for q in prims]

        # vmap without jit: one dispatch per operation for all draws, where compiling them
        # would take seconds.
        clearance, arrays = jax.vmap(expand)(draws)
        drawn.append([Prim(t, *(np.asarray(v) for v in a)) for t, a in zip(types, arrays)])
        ys.append(P.y_bounds(drawn[-1]))
        near = np.asarray(clearance) < world.drone_radius
        if near_start and near.any():
            raise SceneError(
                f"{_where(sc.path, (o.index, o.kind), ranged[0])}: in {int(near.sum())} of "
                f"{FAMILY_CHECK_LAYOUTS} draws of its ranges this obstacle lies on the start "
                f"{list(c.start)} (jitter {list(c.start_jitter)}) or within the drone's radius "
                f"{world.drone_radius:g} m of it; narrow its ranges ({', '.join(ranged)})"
            )
    return drawn, np.stack(ys, axis=1) if ys else np.zeros((FAMILY_CHECK_LAYOUTS, 0, 2), np.float32)


def _one(sub: list[Prim], i: int, dy: float = 0.0) -> list[Prim]:
    """Draw `i` of an obstacle's drawn primitives (`_drawn_obstacles`), moved `dy` along y."""
    return [Prim(q.type, q.pos[i] + np.array([0.0, dy, 0.0], np.float32), q.quat[i], q.size[i]) for q in sub]


def _refuse_closed(world: "World", layouts) -> None:
    """Refuse the family if any of `layouts`, each (obstacles, their primitives), has no path."""
    closed = [(i, why) for i, (obstacles, prims) in enumerate(layouts)
              if (why := closed_section(world.corridor, obstacles, prims, world.drone_radius))]
    if closed:
        raise SceneError(
            f"{world.scene.path}: {NO_PATH} for the drone's radius {world.drone_radius:g} m in {len(closed)} of "
            f"{len(layouts)} drawn layouts; in layout {closed[0][0]}: {closed[0][1]}"
        )


def _check_family(world: "World") -> None:
    """Refuse a family whose ranges can put an obstacle on the start, or leave no path from
    start to goal: `_validate` sees the nominal layout and the ends of each range, not what
    lies between (a sphere whose y ranges across the start; two beams, each drawn anywhere
    in the section, close it where their gaps do not overlap). FAMILY_CHECK_LAYOUTS draws of
    each ranged obstacle are checked against the start, and the first FAMILY_PATH_LAYOUTS
    of them, as whole layouts, for a path. A pool's draws are `_check_pool`'s."""
    if world.is_pool:
        _check_pool(world)
        return
    drawn, _ = _drawn_obstacles(world)
    obstacles = world.scene.obstacles
    _refuse_closed(world, [(obstacles, [_one(sub, i) for sub in drawn]) for i in range(FAMILY_PATH_LAYOUTS)])


def _check_pool(world: "World") -> None:
    """`_check_family` for a pool: FAMILY_CHECK_LAYOUTS draws of each obstacle's ranges, lined
    up by FAMILY_CHECK_LAYOUTS draws of the pool (`pool.draw`, the one `World.sample_layout`
    makes), each layout checked for an obstacle on the start or past the goal, and the first
    FAMILY_PATH_LAYOUTS of them for a path."""
    sc, c = world.scene, world.corridor
    drawn, ys = _drawn_obstacles(world, near_start=False)  # each at the y of its file, not its place
    keys = jax.random.split(jax.random.PRNGKey(0), FAMILY_CHECK_LAYOUTS)
    # Compiled: jax.random's functions, batched without jit, compile one program apiece.
    line_up = jax.jit(jax.vmap(lambda k, y: P.draw(sc.pool, k, y, c.back_y)))
    present, shift = (np.asarray(a) for a in line_up(keys, ys))
    corners = _start_corners(c)
    layouts, on_start, past = [], [], []
    for i in range(FAMILY_CHECK_LAYOUTS):
        held = [k for k in range(len(drawn)) if present[i, k]]
        prims = [_one(drawn[k], i, shift[i, k]) for k in held]
        layouts.append(([sc.obstacles[k] for k in held], prims))
        near = min((float(np.min(G.geom_sdf(q.type, q.pos, q.quat, q.size, corners, xp=np))) for sub in prims
                    for q in sub), default=np.inf)
        on_start.append(near < world.drone_radius)
        past.append(any(ys[i, k, 1] + shift[i, k] > c.goal_y for k in held))
    for what, sel in (("an obstacle lies on the start or within the drone's radius of it", on_start),
                      ("an obstacle reaches past the goal", past)):
        if any(sel):
            raise SceneError(f"{sc.path}: [pool]: in {sum(sel)} of {FAMILY_CHECK_LAYOUTS} drawn layouts {what} "
                             f"(first in layout {sel.index(True)})")
    _refuse_closed(world, layouts[:FAMILY_PATH_LAYOUTS])


# ----------------------------------------------------------------------------- World


@dataclass(frozen=True, eq=False)
class World:
    """A compiled corridor: MuJoCo model (C), MJX models, layout slots and metadata.

    `mjx_model` keeps MuJoCo's contacts (drone vs world only). `physics_model` is the same
    model with contacts off: episodes end at the first touch, and the environment detects it
    exactly from signed distances (`geometry.sdf_all`), so MJX's contact pipeline (3.2x the
    cost of the free-body dynamics at 65,536 drones on an H100, docs/results.md)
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
        """The obstacles of the file: for a pool, those a layout draws from."""
        return len(self.scene.obstacles)

    @property
    def is_pool(self) -> bool:
        """Whether the layouts draw their obstacles from a pool (`Layout.obstacle_present`)."""
        return self.scene.pool is not None

    @property
    def goal_y(self) -> float:
        return self.corridor.goal_y

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the corridor box, x/y/z."""
        c = self.corridor
        return (np.array([-c.width / 2, c.back_y, 0.0]), np.array([c.width / 2, c.length, c.height]))

    def sample_layout(self, key, most=None) -> Layout:
        """Draw one corridor of the family (pure, jittable, vmappable over keys).

        A scene without ranges returns its nominal layout for every key. `most` caps a
        pool's drawn count (`pool.draw`; a curriculum's level); a scene without a pool
        ignores it.
        """
        if not self.scene.is_family:
            return self.nominal
        pool = self.scene.pool
        if pool is not None:
            key, k_pool = jax.random.split(key)
        keys = jax.random.split(key, max(1, len(self.scene.obstacles)))
        params = [_draw(o, k) for k, o in zip(keys, self.scene.obstacles)]
        prims, _, obstacle_y = _expand_scene(self.scene.obstacles, self.corridor, params)
        layout = _layout_from(prims, obstacle_y)
        if pool is None:
            return layout
        present, shift = P.draw(pool, k_pool, obstacle_y, self.corridor.back_y, most)
        return P.place(layout, present, shift, self.obstacle_spans)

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
    # The expansion and checks on the CPU (`on_host`); the layout the World keeps, and its
    # MJX models, on the default device.
    with on_host():
        if drone_radius != scene.checked_radius:
            _validate(scene, drone_radius)

        airframe = Airframe() if airframe is None else airframe
        prims, spans, obstacle_y = _expand_scene(scene.obstacles, scene.corridor, [
            {k: jnp.asarray(v, jnp.float32) for k, v in o.nominal().items()} for o in scene.obstacles
        ])
        types = tuple(p.type for p in prims)
        nominal = _layout_from(prims, obstacle_y)
        if scene.pool is not None:
            nominal = P.place(nominal, *P.nominal(scene.pool, obstacle_y, scene.corridor.back_y), spans)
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
    nominal = to_default_device(nominal)
    # MJX's own default is jax.devices()[0], which in a run over several processes is process
    # 0's device: no other process could address the model.
    device = jax.local_devices()[0]
    mjx_model = mjx.put_model(mj_model, device=device)
    free = mujoco.MjModel.from_xml_string(xml)
    free.geom_sameframe[:n] = 0
    free.geom_contype[:] = 0
    free.geom_conaffinity[:] = 0
    physics_model = mjx.put_model(free, device=device)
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
    _warn_if_costly(world)
    if scene.is_family:
        with on_host():
            _check_family(world)
    return world


def load_world(path, **kwargs) -> World:
    """`compile(load(path), **kwargs)`; `load` checks the scene against the `drone_radius`
    given, so `compile` does not check it again."""
    return compile(load(path, drone_radius=kwargs.get("drone_radius")), **kwargs)
