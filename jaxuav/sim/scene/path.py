"""The path check: is there any way for the drone's sphere from the start to the goal plane?

`parse._check_kind` checks each obstacle alone (its own opening fits the drone). Obstacles
together can still close the corridor: a box filling the section, two beams whose gaps do
not overlap, columns side by side, a sphere as large as the section. Such a corridor would
crash every episode, the expert's too, and training would end at 0% success with no hint
why, so `load` (and `compile` for a family's drawn layouts) refuses it.

The check is a flood fill over a grid of the free space, on the host in numpy (it runs once
per scene, not under jit). Cell centres lie `CELL` m apart across the section, from the side
walls, floor and ceiling inset by the drone's radius r (so a gap against a wall is sampled at
its edge), in y-slices at most min(2 `CELL`, r) apart: an obstacle grown by r is at least 2r
deep along y, so none lies between two slices. A cell is free when its centre is at least r
from every obstacle (exact signed distances, `geometry.geom_sdf`), and the start's cell
must reach the goal slice through free cells that touch by a face, an edge or a corner
(`scipy.ndimage.label`; scipy is a dependency of jax). Slices no obstacle reaches are
merged into one: every cell of them is free, so they connect whatever lies on both sides.

Resolution: an opening wider than the drone's diameter by a cell is always found; one wider
by less may be missed (refused). Past `MAX_CELLS` cells (a section of tens of metres, or
obstacles over a kilometre of corridor) the section's cells grow to stay within it. Between two free cells the sphere stays within half a
cell's diagonal (6 cm) of free, so the grid may pass a drone a few cm larger than r where
it grazes a corner: the check finds closed corridors, it does not replace the kinds' own
opening checks.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from jaxuav.sim import geometry as G
from jaxuav.sim.scene.layout import host, prim_aabb
from jaxuav.sim.scene.schema import Corridor

CELL = 0.05  # m between cell centres across the section: fine against the drone's 0.5 m
# At most this many cells (about 10 bytes each): a larger section, or obstacles spread over
# a longer corridor, is gridded coarser across the section.
MAX_CELLS = 16_000_000
NO_PATH = "no path from start to goal"  # how every refusal of the check begins, after the file


def _grid(n_from: float, n_to: float, step: float) -> np.ndarray:
    return np.linspace(n_from, n_to, max(2, math.ceil((n_to - n_from) / step) + 1))


def closed_section(c: Corridor, obstacles, prims, r: float) -> str | None:
    """Why no sphere of radius r flies from `c.start` to the plane y = `c.goal_y`, or None.

    `obstacles` are the scene's obstacles (their `index` and `kind` name them), `prims[i]`
    the primitives (`layout.Prim`, numpy or jax arrays) of obstacle i. The answer names the
    first y-section the start's free space cannot cross and the obstacles that close it.
    """
    W, H = c.width, c.height
    if W <= 2 * r or H <= 2 * r:
        return f"the section {W:g} x {H:g} m is too small for the drone ({2 * r:g} m across)"
    flat = [(k, host(q)) for k, sub in enumerate(prims) for q in sub]
    if not flat:
        return None
    ys = _grid(c.back_y + r, c.goal_y, min(2 * CELL, r))
    # What each primitive can block: its bounds grown by the drone's radius.
    reach = [(lo - r, hi + r) for lo, hi in (prim_aabb(q, np) for _, q in flat)]

    # Keep the slices an obstacle reaches, the start's, the goal's, and one of each run of
    # slices no obstacle reaches.
    touched = np.zeros(len(ys), bool)
    for lo, hi in reach:
        touched[np.searchsorted(ys, lo[1]):np.searchsorted(ys, hi[1], "right")] = True
    keep = touched | np.r_[True, touched[:-1]]
    start_s = int(np.argmin(np.abs(ys - c.start[1])))
    keep[[start_s, -1]] = True
    start_s = int(np.sum(keep[:start_s]))
    ys = ys[keep]
    cell = max(CELL, math.sqrt((W - 2 * r) * (H - 2 * r) * len(ys) / MAX_CELLS))
    xs, zs = _grid(-W / 2 + r, W / 2 - r, cell), _grid(r, H - r, cell)

    nearest = np.full((len(ys), len(xs), len(zs)), np.inf, np.float32)
    owner = np.full(nearest.shape, -1, np.int32)
    for (k, q), (lo, hi) in zip(flat, reach):
        (a, b), (i, j), (m, n) = ((np.searchsorted(g, lo[e]), np.searchsorted(g, hi[e], "right"))
                                  for e, g in ((1, ys), (0, xs), (2, zs)))
        if a == b or i == j or m == n:
            continue
        pts = np.stack(np.meshgrid(ys[a:b], xs[i:j], zs[m:n], indexing="ij"), -1)[..., [1, 0, 2]]
        d = G.geom_sdf(q.type, q.pos, q.quat, q.size, pts, xp=np).astype(np.float32)
        box = (slice(a, b), slice(i, j), slice(m, n))
        closer = d < nearest[box]
        nearest[box] = np.where(closer, d, nearest[box])
        owner[box] = np.where(closer, k, owner[box])
    free = nearest >= r

    labels, _ = ndimage.label(free, structure=np.ones((3, 3, 3), bool))
    open_start = np.argwhere(free[start_s])
    if len(open_start) == 0:
        return f"the start {list(c.start)} has no free cell around it"
    ix, iz = open_start[np.argmin((xs[open_start[:, 0]] - c.start[0]) ** 2 + (zs[open_start[:, 1]] - c.start[2]) ** 2)]
    mine = labels == labels[start_s, ix, iz]
    if mine[-1].any():
        return None
    last = int(np.max(np.nonzero(mine.any(axis=(1, 2)))[0]))
    # The section the start's free space cannot cross, and every obstacle in it.
    blocking = sorted(set(owner[last + 1][~free[last + 1]].tolist()))
    names = [f"obstacle[{obstacles[k].index}] ({obstacles[k].kind})" for k in blocking]
    who = names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]
    return f"the section at y = {ys[last + 1]:.2f} m is closed by {who}"
