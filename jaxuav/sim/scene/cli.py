"""`python -m jaxuav.sim.scene FILE [--mjcf OUT.xml] [--png OUT.png [--samples N]]`: print
a scene's `summary`, write its compiled MJCF, draw its top and side views (`draw`).

The command lives here, not in `__main__.py`, so that the package can re-export `main` and
`summary`: a package that imports its own `__main__` makes `python -m` run that file twice
and warn (runpy's "found in sys.modules" RuntimeWarning)."""

from __future__ import annotations

import argparse
import pathlib
import sys

import jax
import mujoco
import numpy as np

from jaxuav.sim.scene.draw import corridor_figure
from jaxuav.sim.scene.layout import NUM_WALLS
from jaxuav.sim.scene.parse import scene_path
from jaxuav.sim.scene.pool import max_y_extent
from jaxuav.sim.scene.schema import OBSTACLE_FIELDS, SceneError
from jaxuav.sim.scene.world import World, _fmt, load_world


def summary(world: World) -> str:
    sc, c = world.scene, world.corridor
    lines = [
        f"scene {sc.name!r} ({sc.path}){_family(sc)}",
        f"  corridor: {c.length:g} m long, {c.width:g} m wide, {c.height:g} m high; back wall y = {c.back_y:g}",
        f"  start {list(c.start)} +- {list(c.start_jitter)}; goal y = {c.goal_y:g}",
        f"  {world.num_obstacles} obstacles, {world.num_geoms} static geoms "
        f"(+1 drone sphere r = {world.drone_radius:g} m), MuJoCo ngeom = {world.mj_model.ngeom}",
    ]
    pool = sc.pool
    if pool is not None:
        lines[3] += (f"; a pool: {_span(pool.count, 'd')} of them a layout, {pool.order} order, the first from y "
                     f"{_span(pool.first_y, 'g')}, gaps {_span(pool.gap, 'g')} m")
    oy = np.asarray(world.nominal.obstacle_y)
    for o, (a, b), (y0, y1) in zip(sc.obstacles, world.obstacle_spans, oy):
        names = [k for k in OBSTACLE_FIELDS[o.kind] if not (pool is not None and k == "y")]
        fields = ", ".join(f"{k}={_describe(o.lo[k], o.hi[k])}" for k in names)
        if pool is None:
            where = f"y {y0:6.2f}..{y1:6.2f}"
        else:  # placed by the pool: its extent along y sets where the next one starts
            weight = pool.weights[o.index]
            where = f"y extent <= {max_y_extent(o, c):5.2f}" + (f", weight {weight:g}" if weight != 1 else "")
        lines.append(f"  [{o.index}] {o.kind:<17} {where}  {b - a} geoms  {fields}")
    return "\n".join(lines)


def _family(sc) -> str:
    if sc.pool is not None:
        return " — a family drawn from a pool"
    return " — a family with ranges" if sc.is_family else ""


def _span(lo_hi, fmt: str) -> str:
    lo, hi = lo_hi
    return f"{lo:{fmt}}" if lo == hi else f"{lo:{fmt}} to {hi:{fmt}}"


def _describe(lo, hi) -> str:
    if np.array_equal(lo, hi):
        return _fmt(lo).replace(" ", ",") if np.ndim(lo) else f"{float(lo):g}"
    return f"U[{_fmt(lo).replace(' ', ',')} .. {_fmt(hi).replace(' ', ',')}]"


# Drawing one obstacle primitive of one sampled layout in both views, saving included: 200
# layouts of random.toml (9 primitives each) took 9 s on the 2-core CPU.
DRAW_PRIM_S = 0.005
SLOW_DRAW_S = 30.0  # a drawing estimated to take longer is announced, and reports progress


def draw_seconds(world: World, samples: int) -> float:
    """About how long (s, on the 2-core CPU) `--samples` takes to draw that many layouts."""
    return samples * (world.num_geoms - NUM_WALLS) * DRAW_PRIM_S


def _report_drawing(done: int, total: int) -> None:
    """A `corridor_figure` progress callback: a line on stderr at every tenth of the work."""
    if done % max(1, total // 10) == 0 or done == total:
        print(f"drawing: {done} of {total} layout views", file=sys.stderr, flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jaxuav.sim.scene", description="Inspect a corridor scene file.")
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
            layouts = None
            progress = None
            if args.samples:
                estimate = draw_seconds(world, args.samples)
                if estimate > SLOW_DRAW_S:
                    print(f"warning: --samples {args.samples}: drawing {args.samples} layouts of "
                          f"{world.num_geoms - NUM_WALLS} primitives takes about {estimate:.0f} s "
                          f"({1e3 * estimate / args.samples:.0f} ms a layout on a 2-core CPU); a few dozen "
                          f"show a family's spread as well", file=sys.stderr, flush=True)
                    progress = _report_drawing
                keys = jax.random.split(jax.random.PRNGKey(0), args.samples)
                layouts = jax.vmap(world.sample_layout)(keys)
            corridor_figure(world, layouts=layouts, path=args.png, progress=progress)
            print(f"wrote {args.png}")
    except OSError as e:
        print(f"error: cannot write {e.filename}: {e.strerror}", file=sys.stderr)
        return 2
    return 0
