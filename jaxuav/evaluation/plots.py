"""Matplotlib figures: training curves, per-axis time series, episode GIFs, and trajectories
of evaluated policies over their corridors.

The corridor views themselves (`corridor_figure`, `draw_corridor`, `prim_points`,
`convex_hull`) live in `jaxuav.sim.scene.draw`, which `python -m jaxuav.sim.scene` draws with
too; they are re-exported here under the same names.
"""

from __future__ import annotations

import json
import pathlib
import types

# The backend is the caller's: pyplot picks it at the first figure, not at import, so headless
# runs fall back to Agg and notebooks draw inline.
import matplotlib.pyplot as plt
import numpy as np
from PIL import Image

from jaxuav.sim import scene as sc
from jaxuav.sim.scene.draw import (  # noqa: F401  (re-exported: plots.corridor_figure etc.)
    _VIEWS,
    convex_hull,
    corridor_figure,
    draw_corridor,
    prim_points,
)
from jaxuav.training.logs import read_metrics

def _series(rows, key):
    pts = [(r["env_steps"], r[key]) for r in rows if key in r and r[key] == r[key]]
    if not pts:
        return np.zeros(0), np.zeros(0)
    x, y = zip(*pts)
    return np.asarray(x, float), np.asarray(y, float)


CURVES = (("episode/return", "episode return (train)"), ("episode/success", "success (train episodes)"),
          ("eval/success_rate", "eval success (deterministic)"), ("eval/obstacles_passed", "obstacles passed (eval)"))


def training_curves(runs, path=None, labels=None, groups=None):
    """Reward and success curves vs env steps (paper Figs. 12, 15, 16).

    `runs`: list of metric-row lists (metrics.jsonl of each run). Runs sharing a `groups`
    label are drawn as their mean with a min-max band over seeds.
    """
    labels = labels or [f"run {i}" for i in range(len(runs))]
    groups = groups or labels
    fig, axes = plt.subplots(1, len(CURVES), figsize=(4.5 * len(CURVES), 3.4), constrained_layout=True)
    for ax, (key, title) in zip(axes, CURVES):
        for g in dict.fromkeys(groups):
            members = [r for r, gg in zip(runs, groups) if gg == g]
            series = [_series(r, key) for r in members]
            series = [s for s in series if len(s[0])]
            if not series:
                continue
            # Every seed's points, each seed drawn only over the steps it ran: a seed that stopped
            # early is neither held at its last value nor cuts the others short.
            grid = np.unique(np.concatenate([x for x, _ in series]))
            ys = np.stack([np.where((grid >= x[0]) & (grid <= x[-1]), np.interp(grid, x, y), np.nan)
                           for x, y in series])
            (line,) = ax.plot(grid, np.nanmean(ys, 0), marker="o" if len(grid) < 3 else None,  # one eval is a point
                              label=f"{g}" + (f" ({len(series)} seeds)" if len(series) > 1 else ""))
            if len(series) > 1:
                ax.fill_between(grid, np.nanmin(ys, 0), np.nanmax(ys, 0), color=line.get_color(), alpha=0.2)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("env steps")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
        ax.grid(alpha=0.3)
    drawn = [ax for ax in axes if ax.lines]  # the legend goes on the first panel with a curve
    if drawn:
        drawn[0].legend(fontsize=8)
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def time_series(series: dict, ylabels, title, path=None, episodes=None):
    """Per-axis curves vs decision step (paper Figs. 14 and 18); `series`: label -> [E, T, 3]."""
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.4), constrained_layout=True)
    for j, ax in enumerate(axes):
        for i, (label, arr) in enumerate(series.items()):
            arr = np.asarray(arr)
            sel = range(arr.shape[0]) if episodes is None else episodes
            for n, e in enumerate(sel):
                ax.plot(arr[e, :, j], color=f"C{i}", lw=0.8, alpha=0.7, label=label if n == 0 else None)
        ax.set_xlabel("decision step")
        ax.set_ylabel(ylabels[j])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


POSITION_LABELS = ("x [m]", "y [m]", "z [m]")
VELOCITY_LABELS = ("vx [m/s]", "vy [m/s]", "vz [m/s]")
EULER_LABELS = ("roll [deg]", "pitch [deg]", "yaw [deg]")


def episode_gif(world, layout, pos, frames, path, every: int = 2, fps: int = 10):
    """Animated GIF: grayscale camera frames beside the moving top view of one episode.

    pos [T, 3] (NaN after the end), frames uint8 [T, H, W].
    """
    valid = np.isfinite(pos[:, 0])
    n = int(valid.sum())
    images = []
    fig, (ax_cam, ax_top) = plt.subplots(1, 2, figsize=(10, 2.8), gridspec_kw=dict(width_ratios=[1, 2.2]),
                                         constrained_layout=True)
    draw_corridor(ax_top, world, layout, "top")
    (trail,) = ax_top.plot([], [], color="tab:blue", lw=1)
    (dot,) = ax_top.plot([], [], "o", color="tab:blue", ms=5)
    im = ax_cam.imshow(frames[0], cmap="gray", vmin=0, vmax=255)
    ax_cam.set_axis_off()
    title = ax_cam.set_title("", fontsize=9)
    for t in list(range(0, n, every)) + [n - 1]:
        im.set_data(frames[t])
        trail.set_data(pos[: t + 1, 1], pos[: t + 1, 0])
        dot.set_data([pos[t, 1]], [pos[t, 0]])
        title.set_text(f"camera, step {t}")
        fig.canvas.draw()
        images.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    frames_p = _paletted(images)
    frames_p[0].save(path, save_all=True, append_images=frames_p[1:], duration=int(1000 / fps), loop=0)
    return len(frames_p)


def _paletted(images, grays: int = 192):
    """RGB frames -> paletted PIL images sharing one palette: a gray ramp and the plot's colours.

    A per-frame adaptive palette spent its few entries on the camera's many grays, so the trail
    lost its blue, the camera took on the trail's blue-gray and colours flickered between frames.
    Here grays map to the nearest of `grays` even levels (within 255 / (grays - 1) / 2 of the
    camera's value) and coloured pixels to the nearest of up to 256 - `grays` colours median-cut
    from every frame's colours, so the same colour is the same entry in every frame.
    """
    wide = [a.astype(np.int16) for a in images]
    coloured = [np.ptp(a, axis=-1) > 8 for a in wide]
    uniq = np.unique(np.concatenate([a[m] for a, m in zip(images, coloured)]), axis=0)
    n = min(256 - grays, len(uniq))
    extra = np.zeros((0, 3), np.uint8)
    if n:
        q = Image.fromarray(uniq[None]).quantize(colors=n, method=Image.Quantize.MEDIANCUT)
        extra = np.asarray(q.getpalette()[: 3 * n], np.uint8).reshape(-1, 3)
    ramp = np.round(np.linspace(0, 255, grays)).astype(np.uint8)
    table = np.concatenate([np.repeat(ramp[:, None], 3, 1), extra])
    table = np.concatenate([table, np.zeros((256 - len(table), 3), np.uint8)]).reshape(-1).tolist()
    out = []
    for a16, m in zip(wide, coloured):
        idx = np.round(a16.mean(-1) * ((grays - 1) / 255)).astype(np.uint8)
        if n and m.any():
            c = a16[m].astype(np.int32)
            d = ((c[:, None, :] - extra[None].astype(np.int32)) ** 2).sum(-1)
            idx[m] = grays + d.argmin(1)
        im = Image.fromarray(idx, "P")
        im.putpalette(table)
        out.append(im)
    return out


# ----------------------------------------------------------------------------- notebooks


def repo_path(path) -> pathlib.Path:
    """`path` as given, or, when it is relative and not found from the working directory,
    from the repository's root (where `train.py` writes `runs/`): so that a notebook started
    from `notebooks/` finds `runs/...` as the README's commands wrote it."""
    p = pathlib.Path(path)
    if not p.exists() and not p.is_absolute() and (sc.SCENES_DIR.parent / p).exists():
        return sc.SCENES_DIR.parent / p
    return p


def load_eval(eval_dir) -> dict:
    """An eval.py output dir -> {'summary': dict, 'arrays': {scene: {field: array}}}.
    A relative path is looked up from the repository's root too (`repo_path`)."""
    d = repo_path(eval_dir)
    if not (d / "summary.json").is_file() or not (d / "trajectories.npz").is_file():
        raise FileNotFoundError(f"{eval_dir}: no eval.py output there (summary.json and trajectories.npz; "
                                "write one with `python eval.py RUN --out DIR`)")
    summary = json.loads((d / "summary.json").read_text())
    arrays = {}
    with np.load(d / "trajectories.npz") as z:
        for k in z.files:
            scene, field = k.rsplit(".", 1)  # a scene's name may hold dots; a field's never does
            arrays.setdefault(scene, {})[field] = z[k]
    return {"summary": summary, "arrays": arrays}


def load_metrics(path) -> list[dict]:
    """A train metrics.jsonl (or its run dir) -> list of rows, read as a resume reads them
    (`logs.read_metrics`: a line cut off mid-write by a running or killed run is dropped).
    A relative path is looked up from the repository's root too (`repo_path`)."""
    p = repo_path(path)
    p = p / "metrics.jsonl" if p.is_dir() else p
    if not p.is_file():
        raise FileNotFoundError(f"{path}: no metrics.jsonl there (a run directory of train.py; "
                                "train one with `python train.py --out DIR`)")
    return read_metrics(p)


def common_scenes(evals: dict) -> list[str]:
    """The scenes every evaluation in `evals` (label -> load_eval(...)) flew, in the first's
    order: the ones `compare_trajectories` and `compare_series` can draw for all of them."""
    flown = [set(ev["arrays"]) for ev in evals.values()]
    first = next(iter(evals.values()))["arrays"] if evals else {}
    return [s for s in first if all(s in f for f in flown)]


def _check_scene(evals: dict, scene: str) -> None:
    missing = {label: sorted(ev["arrays"]) for label, ev in evals.items() if scene not in ev["arrays"]}
    if missing:
        raise ValueError(f"scene {scene!r} was not flown by " + "; ".join(f"{k} (flew {', '.join(v) or 'nothing'})"
                                                                          for k, v in missing.items())
                         + f"; scenes flown by all: {common_scenes(evals) or 'none'}")


def compare_trajectories(evals: dict, scene: str, world=None, path=None):
    """Top/side views with every policy's trajectories in its own colour (paper Figs. 13, 17).

    `evals`: label -> load_eval(...) result. A family's trajectories are drawn over the
    layouts the first policy's episodes flew (translucent, one per episode; the same draws
    for every policy evaluated with the same --seed), not over its nominal corridor. Every
    policy must have flown `scene` (`common_scenes`).
    """
    _check_scene(evals, scene)
    if world is None:
        row = next(iter(evals.values()))["summary"]["scenes"][scene]
        if "scene_toml" in row:  # the corridor as flown, wherever its file has gone
            world = sc.compile(sc.loads(row["scene_toml"], row["scene"]))
        else:
            world = sc.load_world(row["scene"])
    lo, hi = world.bounds
    first = next(iter(evals.values()))["arrays"][scene]
    layouts = [None]
    if world.scene.is_family and "layout_geom_pos" in first:
        layouts = [types.SimpleNamespace(geom_pos=p, geom_quat=q, geom_size=z) for p, q, z in
                   zip(first["layout_geom_pos"], first["layout_geom_quat"], first["layout_geom_size"])]
    fig, axes = plt.subplots(2, 1, figsize=(min(16, 2 + (hi[1] - lo[1]) * 0.35), 5.5), constrained_layout=True)
    for ax, view in zip(axes, ("top", "side")):
        for i, layout in enumerate(layouts):
            draw_corridor(ax, world, layout, view, alpha=max(0.08, 0.6 / len(layouts)), bounds=i == 0)
        h, v = _VIEWS[view][:2]
        for i, (label, ev) in enumerate(evals.items()):
            pos = ev["arrays"][scene]["pos"]
            for e in range(pos.shape[0]):
                ax.plot(pos[e, :, h], pos[e, :, v], color=f"C{i}", lw=0.8, alpha=0.6, label=label if e == 0 else None)
        ax.set_title(f"{scene}: {view} view", fontsize=10)
    axes[0].legend(fontsize=8, loc="upper right")
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def compare_series(evals: dict, scene: str, field: str, path=None, episode: int = 0):
    """One episode per policy: position, velocity or attitude vs step (Figs. 14, 18)."""
    labels = {"pos": POSITION_LABELS, "vel": VELOCITY_LABELS, "euler": EULER_LABELS}[field]
    _check_scene(evals, scene)
    series = {}
    for label, ev in evals.items():
        a = ev["arrays"][scene][field]
        series[label] = np.rad2deg(a) if field == "euler" else a
    return time_series(series, labels, f"{scene}: {field} (episode {episode})", path, episodes=[episode])


def convergence(rows: list[dict], key: str = "eval/success_rate", threshold: float = 0.9):
    """(env steps, wall seconds, episodes) when `key` first reaches `threshold`, else None."""
    episodes = 0.0
    for r in rows:
        episodes += r.get("chunk/episodes", 0.0)
        if r.get(key, -np.inf) >= threshold:
            return {"env_steps": r["env_steps"], "wall_s": r["wall_s"], "episodes": episodes}
    return None
