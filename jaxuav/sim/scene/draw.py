"""Matplotlib views of a corridor: top and side views of its walls, goal line and obstacles
(one layout or several of a family), trajectories over them; `python -m jaxuav.sim.scene
--png` draws with `corridor_figure`.

Every obstacle primitive is convex, so its projection onto a view plane is the convex hull
of projected surface samples: one routine draws boxes (rotated too), capsules and spheres.
"""

from __future__ import annotations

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
    for i, t in enumerate(world.geom_types):
        if t == G.PLANE:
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
    ax.set_ylabel(vl)
    ax.set_aspect("equal")
    return ax


def _layout_at(layouts, i):
    return jax.tree.map(lambda a: np.asarray(a)[i], layouts)


def corridor_figure(world, layouts=None, trajectories=None, path=None, title=None, progress=None):
    """Top and side views of a corridor, optionally several layouts and trajectories over it.

    `layouts`: a batched Layout (leading axis) drawn translucent; `trajectories`: positions
    [E, T, 3] (NaN-padded after an episode's end) or a list of [T_i, 3] arrays. `progress`,
    if given, is called with (layouts drawn, layouts to draw) after each layout of each view:
    thousands of layouts take minutes.
    """
    import matplotlib.pyplot as plt  # only to draw, as in `draw_corridor`

    lo, hi = world.bounds
    span = hi[1] - lo[1]
    fig, axes = plt.subplots(2, 1, figsize=(min(16, 2 + span * 0.35), 5.5), constrained_layout=True)
    for ax, view in zip(axes, ("top", "side")):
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
        ax.set_title(f"{title or world.scene.name}: {view} view", fontsize=10)
        ax.plot([world.corridor.start[1]], [world.corridor.start[0 if view == 'top' else 2]], "k^", ms=5)
    if path is not None:
        fig.savefig(path, dpi=120)
        plt.close(fig)
    return fig
