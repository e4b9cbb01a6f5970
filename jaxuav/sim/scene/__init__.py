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

The package, by layer (each module imports only those above it):

    schema.py    SceneError, FieldSpec and the field schemas, Corridor, Obstacle, Scene
    layout.py    each obstacle kind's primitives (Prim, EXPAND), the walls, Layout
    path.py      closed_section: the flood fill that finds a corridor with no path to the goal
    pool.py      a [pool]'s draw: which obstacles a layout holds, their order and places along
                 y, the parking of the others (draw, place, PARK_GAP)
    parse.py     TOML -> validated Scene (loads, load, load_with_text), scene_path, suites of
                 scenes (suite_path, suite_scenes, suites, entry_scenes), EVALUATION_ONLY and
                 check_trainable, _validate
    world.py     World, compile, MJCF text, load_world, the check of a family's draws
    draw.py      matplotlib top and side views (corridor_figure); imports matplotlib only to draw
    cli.py       `python -m jaxuav.sim.scene` (summary, main); __main__.py runs it
"""

from jaxuav.sim.scene.schema import (
    CORRIDOR_FIELDS,
    DEFAULT_DRONE_RADIUS,
    OBSTACLE_FIELDS,
    Corridor,
    FieldSpec,
    POOL_ORDERS,
    Obstacle,
    Pool,
    Scene,
    SceneCostWarning,
    SceneError,
)
from jaxuav.sim.scene.layout import (
    ARCH_SLICES,
    EPS_SIZE,
    EXPAND,
    NUM_WALLS,
    WALL_OVERLAP,
    Layout,
    Prim,
    prim_aabb,
)
from jaxuav.sim.scene.parse import (EVALUATION_ONLY, SCENES_DIR, check_trainable, config_name, entry_scenes,
                                    evaluation_only, load, load_with_text, loads, read_text, scene_path, suite_path,
                                    suite_scenes, suites)
from jaxuav.sim.scene.path import closed_section
from jaxuav.sim.scene.pool import PARK_GAP, geom_obstacle
from jaxuav.sim.scene.world import (
    COSTLY_GEOMS, FAMILY_CHECK_LAYOUTS, FAMILY_PATH_LAYOUTS, SHIPPED_GEOMS, World, compile, load_world,
    step_compile_seconds,
)
from jaxuav.sim.scene.cli import draw_seconds, main, summary

__all__ = [
    "ARCH_SLICES", "CORRIDOR_FIELDS", "COSTLY_GEOMS", "DEFAULT_DRONE_RADIUS", "EPS_SIZE", "EVALUATION_ONLY", "EXPAND",
    "FAMILY_CHECK_LAYOUTS", "FAMILY_PATH_LAYOUTS", "NUM_WALLS", "OBSTACLE_FIELDS", "PARK_GAP", "POOL_ORDERS",
    "SCENES_DIR", "SHIPPED_GEOMS", "WALL_OVERLAP", "Corridor", "FieldSpec", "Layout", "Obstacle", "Pool", "Prim",
    "Scene", "SceneCostWarning", "SceneError", "World", "check_trainable", "closed_section", "compile", "config_name",
    "draw_seconds", "entry_scenes", "evaluation_only", "geom_obstacle", "load", "load_with_text", "load_world",
    "loads", "main", "prim_aabb", "read_text", "scene_path", "step_compile_seconds", "suite_path", "suite_scenes",
    "suites", "summary",
]
