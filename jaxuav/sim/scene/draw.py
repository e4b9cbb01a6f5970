"""Matplotlib views of a corridor: top and side views of its walls, goal line and numbered
obstacles (one layout or several of a family), x-z cross-sections of the obstacles whose
openings those views hide, trajectories over them; `python -m jaxuav.sim.scene --png` draws
with `corridor_figure`.

Every obstacle primitive is convex, so its projection onto a view plane is the convex hull
of projected surface samples: one routine draws boxes (rotated too), capsules and spheres.
"""

from __future__ import annotations

import types

import jax
import numpy as np

from jaxuav.sim import geometry as G

_VIEWS = {"top": (1, 0, "y [m]", "x [m]"), "side": (1, 2, "y [m]", "z [m]")}


def _sphere_dirs(n: int = 24) -> np.ndarray:
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    rings = [np.stack([np.cos(t) * np.cos(e), np.sin(t) * np.cos(e), np.full_like(t, np.sin(e))], -1)
             for e in np.linspace(-np.pi / 2, np.pi / 2, 9)]
    return np.concatenate(rings)


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    w, u = q[0], q[1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def prim_points(geom_type: int, pos, quat, size) -> np.ndarray:
    """Surface samples [n, 3] (world frame) of one convex primitive."""
    pos, quat, size = (np.asarray(a, dtype=float) for a in (pos, quat, size))
    if geom_type == G.BOX:
        local = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float) * size
    elif geom_type == G.SPHERE:
        local = _sphere_dirs() * size[0]
    elif geom_type == G.CAPSULE:
        s = _sphere_dirs() * size[0]
        local = np.concatenate([s + [0, 0, size[1]], s - [0, 0, size[1]]])
    else:
        raise ValueError(f"cannot draw geom type {geom_type}")
    return pos + _rotate(quat, local)


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Andrew's monotone chain; points [n, 2] -> hull vertices in counter-clockwise order."""
    pts = sorted(set(map(tuple, np.round(points, 9))))
    if len(pts) <= 2:
        return np.array(pts)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def half(seq):
        out = []
        for p in seq:
            while len(out) >= 2 and cross(out[-2], out[-1], p) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(reversed(pts))
    return np.array(lower[:-1] + upper[:-1])


def draw_corridor(ax, world, layout=None, view: str = "top", color="tab:red", alpha=0.6, bounds=True):
    """Draw the corridor outline, goal line and every obstacle of `layout` (default nominal)."""
    # matplotlib is imported only to draw: the environment imports the scene package in
    # every process, and none of those may pay for (or need) matplotlib.
    from matplotlib.patches import Polygon

    layout = world.nominal if layout is None else layout
    h, v, hl, vl = _VIEWS[view]
    lo, hi = world.bounds
    if bounds:
        ax.plot([lo[h], hi[h], hi[h], lo[h], lo[h]], [lo[v], lo[v], hi[v], hi[v], lo[v]], color="0.3", lw=1)
        ax.axvline(world.goal_y, color="tab:green", ls="--", lw=1)
    pos, quat, size = (np.asarray(a) for a in (layout.geom_pos, layout.geom_quat, layout.geom_size))
    held = present_geoms(world, layout)
    for i, t in enumerate(world.geom_types):
        if t == G.PLANE or not held[i]:
            continue
        pts = prim_points(t, pos[i], quat[i], size[i])[:, [h, v]]
        # Clip to the corridor so primitives that run into the walls draw as they appear.
        pts = np.clip(pts, [lo[h], lo[v]], [hi[h], hi[v]])
        hull = convex_hull(pts)
        if len(hull) >= 3:
            ax.add_patch(Polygon(hull, closed=True, fc=color, ec="none", alpha=alpha))
    ax.set_xlim(lo[h], hi[h])
    ax.set_ylim(lo[v], hi[v])
    ax.set_xlabel(hl)
    if not ax.get_ylabel():
        ax.set_ylabel(vl)
    ax.set_aspect("equal")
    return ax


def _layout_at(layouts, i):
    if isinstance(layouts, types.SimpleNamespace):  # a layout read back from a file: no pytree
        return types.SimpleNamespace(**{k: None if v is None else np.asarray(v)[i] for k, v in vars(layouts).items()})
    return jax.tree.map(lambda a: np.asarray(a)[i], layouts)


def each_layout(world, layouts) -> list:
    """One layout per entry: the nominal one, or each of a batched Layout's."""
    if layouts is None:
        return [world.nominal]
    return [_layout_at(layouts, i) for i in range(np.asarray(layouts.geom_pos).shape[0])]


# Kinds whose way through neither view shows: the primitives of each fill the corridor's width
# in the top view and its height in the side view, so a window, an arch, a U-channel and an
# inclined cylinder all draw as a solid wall there. Only a cut across the corridor (x-z, at
# the obstacle's y) shows the opening the drone has to fly through.
SECTION_KINDS = ("window", "arch", "u_channel", "inclined_cylinder")
SECTION_STEP = 0.02  # m between the samples of a cross-section


def obstacle_y(world, layout) -> np.ndarray:
    """[N_b, 2] each obstacle's near and far y in `layout` (its `obstacle_y` when it has one,
    else from the primitives' surface samples: a layout read back from trajectories.npz)."""
    if getattr(layout, "obstacle_y", None) is not None:
        return np.asarray(layout.obstacle_y, float)
    pos, quat, size = (np.asarray(a) for a in (layout.geom_pos, layout.geom_quat, layout.geom_size))
    out = []
    for a, b in world.obstacle_spans:
        ys = np.concatenate([prim_points(world.geom_types[i], pos[i], quat[i], size[i])[:, 1] for i in range(a, b)])
        out.append((ys.min(), ys.max()))
    return np.asarray(out, float).reshape(-1, 2)


def obstacle_present(world, layout) -> np.ndarray:
    """[N_b] bool: the obstacles `layout` holds (a pool's draw; all of them otherwise, and in
    a layout recorded without the field)."""
    present = getattr(layout, "obstacle_present", None)
    return np.ones(world.num_obstacles, bool) if present is None else np.asarray(present, bool)


def present_geoms(world, layout) -> np.ndarray:
    """[G] bool: the static geoms drawn, the walls and those of the obstacles `layout` holds."""
    held = np.ones(world.num_geoms, bool)
    for (a, b), here in zip(world.obstacle_spans, obstacle_present(world, layout)):
        held[a:b] = here
    return held


def section_obstacles(world) -> list[int]:
    """Indices (file order) of the obstacles drawn in cross-section (`SECTION_KINDS`)."""
    return [i for i, o in enumerate(world.scene.obstacles) if o.kind in SECTION_KINDS]


def obstacle_section(world, layout, index: int, y: float, step: float = SECTION_STEP):
    """The cut of obstacle `index` of `layout` by the plane at `y`: (xs [nx], zs [nz], signed
    distance [nz, nx] from the centre of each `step`-sized cell of the corridor's x-z
    rectangle to the obstacle's primitives, negative inside)."""
    lo, hi = world.bounds
    # Samples at the centres of cells: a primitive's face on a sample's line would leave a
    # seam where two boxes meet (each its float32 rounding outside the other).
    nx, nz = (max(1, int(round((hi[k] - lo[k]) / step))) for k in (0, 2))
    xs = lo[0] + (np.arange(nx) + 0.5) * (hi[0] - lo[0]) / nx
    zs = lo[2] + (np.arange(nz) + 0.5) * (hi[2] - lo[2]) / nz
    x, z = np.meshgrid(xs, zs)
    p = np.stack([x, np.full_like(x, y), z], -1)
    pos, quat, size = (np.asarray(a, float) for a in (layout.geom_pos, layout.geom_quat, layout.geom_size))
    a, b = world.obstacle_spans[index]
    d = np.min([G.geom_sdf(world.geom_types[i], pos[i], quat[i], size[i], p, xp=np) for i in range(a, b)], axis=0)
    return xs, zs, d


def draw_section(ax, world, layouts=None, index: int = 0, color="0.55"):
    """Obstacle `index` cut across the corridor at the middle of its y extent: the x-z plane
    seen from the start (x to the right, z up), with the drone centre's limit (the solid
    grown by the drone's radius) dashed. Over several layouts of a family, each point is
    shaded by the fraction of layouts in which it is solid, each layout cut at its own y,
    and the limit is the nominal layout's. Returns the planes' y [layouts]."""
    from matplotlib.colors import to_rgb  # only to draw, as in `draw_corridor`

    lo, hi = world.bounds
    each = each_layout(world, layouts)
    # A pool's obstacle is cut in the layouts that hold it (in none: the nominal one's shape).
    each = [lay for lay in each if obstacle_present(world, lay)[index]] or [world.nominal]
    ys = np.array([obstacle_y(world, lay)[index].mean() for lay in each])
    solid = None
    for lay, y in zip(each, ys):
        xs, zs, d = obstacle_section(world, lay, index, y)
        solid = (d <= 0.0) + (0.0 if solid is None else solid)
    rgba = np.zeros(solid.shape + (4,))
    rgba[..., :3] = to_rgb(color)
    rgba[..., 3] = 0.9 * solid / len(each)
    ax.imshow(rgba, origin="lower", extent=(lo[0], hi[0], lo[2], hi[2]), interpolation="nearest", zorder=1)
    if len(each) > 1:  # the limit of the nominal layout; one layout's is its own cut's
        xs, zs, d = obstacle_section(world, world.nominal, index, float(obstacle_y(world, world.nominal)[index].mean()))
    if d.min() < world.drone_radius < d.max():
        ax.contour(xs, zs, d, levels=[world.drone_radius], colors="0.25", linestyles="--", linewidths=0.8, zorder=2)
    ax.plot([lo[0], hi[0], hi[0], lo[0], lo[0]], [lo[2], lo[2], hi[2], hi[2], lo[2]], color="0.3", lw=1)
    o = world.scene.obstacles[index]
    where = f"y = {ys.mean():.1f} m" if np.ptp(ys) < 0.05 else f"y = {ys.min():.1f} to {ys.max():.1f} m"
    ax.set_title(f"obstacle {index + 1} ({o.kind}): x-z at {where}", fontsize=9)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[2], hi[2])
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_aspect("equal")
    return ys


def label_obstacles(ax, world, layouts=None, kinds: bool = True):
    """Each obstacle's number (its 1-based place in the scene file, as evaluation reports name
    them: 'obstacle 3 (window)') above a top or side view at its middle y (the mean over
    `layouts`), and with `kinds` its kind: '3 window'. A pool's obstacle is placed at its mean
    over the layouts that hold it, and left out where none does."""
    each = each_layout(world, layouts)
    mids = np.array([obstacle_y(world, lay).mean(axis=1) for lay in each])
    held = np.array([obstacle_present(world, lay) for lay in each])
    count = held.sum(axis=0)
    mid = np.where(held, mids, 0.0).sum(axis=0) / np.maximum(count, 1)
    for i, (o, y) in enumerate(zip(world.scene.obstacles, mid)):
        if not count[i]:
            continue
        text = f"{i + 1} {o.kind}" if kinds else f"{i + 1}"
        ax.annotate(text, xy=(y, 1.0), xycoords=("data", "axes fraction"), xytext=(0, 2), textcoords="offset points",
                    ha="center", va="bottom", fontsize=8, color="0.15")


def corridor_axes(world, sections: bool = True):
    """An empty figure for a corridor: the top and side views at their true proportions
    (metres equal on both axes), and below them one cross-section per `section_obstacles`,
    at least four places wide (so that one section is drawn as large as each of four).
    Returns (figure, top axes, side axes, {obstacle index: section axes})."""
    import matplotlib.pyplot as plt  # only to draw, as in `draw_corridor`

    lo, hi = world.bounds
    span, width, height = hi[1] - lo[1], hi[0] - lo[0], hi[2] - lo[2]
    fig_w = min(16.0, 2.0 + span * 0.35)
    scale = (fig_w - 1.2) / span  # inches per metre along the views
    views_h = scale * (width + height) + 1.6  # the views, their titles, labels and obstacle numbers
    which = section_obstacles(world) if sections else []
    sec_h = 2.4 if which else 0.0
    fig = plt.figure(figsize=(fig_w, views_h + sec_h), layout="constrained")
    if which:
        top_fig, bottom = fig.subfigures(2, 1, height_ratios=[views_h, sec_h])
    else:
        top_fig, bottom = fig, None
    top, side = top_fig.subplots(2, 1, height_ratios=[width, height])
    # The views' names beside their axes: above them are the obstacles' numbers.
    top.set_ylabel("top view\nx [m]")
    side.set_ylabel("side view\nz [m]")
    axes = {}
    if which:
        cols = bottom.subplots(1, max(len(which), 4), squeeze=False)[0]
        for i, ax in zip(which, cols):
            axes[i] = ax
        for ax in cols[len(which):]:
            ax.set_axis_off()
    return fig, top, side, axes


def corridor_figure(world, layouts=None, trajectories=None, path=None, title=None, progress=None):
    """Top and side views of a corridor, its obstacles numbered, and the x-z cross-section of
    each obstacle whose opening neither view shows (`SECTION_KINDS`); optionally several
    layouts and trajectories over it.

    `layouts`: a batched Layout (leading axis) drawn translucent; `trajectories`: positions
    [E, T, 3] (NaN-padded after an episode's end) or a list of [T_i, 3] arrays. `progress`,
    if given, is called with (layouts drawn, layouts to draw) after each layout of each view:
    thousands of layouts take minutes.
    """
    import matplotlib.pyplot as plt  # only to draw, as in `draw_corridor`

    fig, top, side, sections = corridor_axes(world)
    for ax, view in ((top, "top"), (side, "side")):
        if layouts is None:
            draw_corridor(ax, world, None, view)
        else:
            n = np.asarray(layouts.geom_pos).shape[0]
            done = 0 if view == "top" else n
            for i in range(n):
                draw_corridor(ax, world, _layout_at(layouts, i), view, alpha=max(0.08, 0.6 / n), bounds=i == 0)
                if progress is not None:
                    progress(done + i + 1, 2 * n)
        if trajectories is not None:
            h, v = _VIEWS[view][:2]
            for tr in trajectories:
                tr = np.asarray(tr)
                ax.plot(tr[:, h], tr[:, v], lw=0.8, alpha=0.8)
        label_obstacles(ax, world, layouts, kinds=view == "top")
        ax.plot([world.corridor.start[1]], [world.corridor.start[0 if view == 'top' else 2]], "k^", ms=5)
    for i, ax in sections.items():
        draw_section(ax, world, layouts, i, color="tab:red")
    top.set_xlabel("")  # the side view's, below it, names the same y; here it hid the numbers
    fig.suptitle(title or world.scene.name, fontsize=11)
    if path is not None:
        fig.savefig(path, dpi=120)
        plt.close(fig)
    return fig
