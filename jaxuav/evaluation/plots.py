"""Matplotlib figures: training curves, per-axis time series, episode GIFs, and trajectories
of evaluated policies over their corridors.

The corridor views themselves (`corridor_figure`, `draw_corridor`, `prim_points`,
`convex_hull`) live in `jaxuav.sim.scene.draw`, which `python -m jaxuav.sim.scene` draws with
too; they are re-exported here under the same names.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import tomllib
import types

# The backend is the caller's: pyplot picks it at the first figure, not at import, so headless
# runs fall back to Agg and notebooks draw inline.
import jax
import matplotlib.pyplot as plt
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
import numpy as np
from PIL import Image

from jaxuav.sim import scene as sc
from jaxuav.sim.scene.draw import (  # noqa: F401  (re-exported: plots.corridor_figure etc.)
    _VIEWS,
    convex_hull,
    corridor_axes,
    corridor_figure,
    draw_corridor,
    draw_section,
    each_layout,
    label_obstacles,
    obstacle_y,
    prim_points,
)
from jaxuav.evaluation import report
from jaxuav.training.curriculum import METRIC as CURRICULUM_METRIC
from jaxuav.training.logs import has_episode_means, read_metrics


def _series(rows, key, x="env_steps"):
    """(x, values) of `key` over the rows that hold it (not NaN), x a row field (env steps,
    or `wall_s`); an `episode/` mean only where the chunk ended episodes
    (`logs.has_episode_means`)."""
    chunk_means = key.startswith("episode/")
    pts = [(r[x], r[key]) for r in rows
           if key in r and r[key] == r[key] and (not chunk_means or has_episode_means(r))]
    if not pts:
        return np.zeros(0), np.zeros(0)
    xs, ys = zip(*pts)
    return np.asarray(xs, float), np.asarray(ys, float)


def _seed_band(ax, series, colour, style, clip_on=True):
    """The mean of `series` (one (x, y) per seed) and, for several, their min-max band. Each
    seed counts only over the x it ran: one that stopped early is neither held at its last
    value nor cuts the others short."""
    grid = np.unique(np.concatenate([x for x, _ in series]))
    ys = np.stack([np.where((grid >= x[0]) & (grid <= x[-1]), np.interp(grid, x, y), np.nan) for x, y in series])
    style = dict(style)
    if len(grid) < 3:  # a training series of one or two chunks is points too
        style.setdefault("marker", "o")
        style.setdefault("ms", 3)
    ax.plot(grid, np.nanmean(ys, 0), color=colour, clip_on=clip_on, **style)
    if len(series) > 1:
        ax.fill_between(grid, np.nanmin(ys, 0), np.nanmax(ys, 0), color=colour, alpha=0.15, lw=0)


@dataclasses.dataclass(frozen=True)
class Panel:
    """One panel of `training_curves`: its title, its y axis and the metrics drawn in it,
    each (metrics key, what it is: 'train' for a chunk's mean over its training episodes or
    updates, 'eval' for a deterministic evaluation, drawn with markers at the points there
    are, 'eval_scenes' for the mean of the evaluations on a run's `eval_scenes`)."""

    title: str
    ylabel: str
    series: tuple
    ylim: tuple | None = None  # fixed limits (rates: [0, 1]), else autoscaled
    log: bool = False  # a log y axis while every value is positive
    total: bool = False  # the corridor's obstacle count bounds it (`training_curves(obstacles=)`)


PANELS = (
    Panel("return", "return per episode (sum of rewards)", (("episode/return", "train"), ("eval/return", "eval"))),
    Panel("success", "success rate", (("episode/success", "train"), ("eval/success_rate", "eval"),
                                      ("eval_scenes/success_rate", "eval_scenes")), ylim=(0.0, 1.0)),
    Panel("obstacles passed", "obstacles passed per episode", (("episode/obstacles_passed", "train"),
                                                               ("eval/obstacles_passed", "eval"),
                                                               (CURRICULUM_METRIC, "curriculum")), total=True),
    Panel("first obstacle passed", "fraction of eval episodes", (("eval/first_obstacle_rate", "eval"),),
          ylim=(0.0, 1.0)),
    Panel("collisions", "collision rate", (("episode/collision", "train"), ("eval/collision", "eval"),
                                           ("eval_scenes/collision", "eval_scenes")), ylim=(0.0, 1.0)),
    Panel("closest approach", "min clearance per episode [m]", (("episode/min_clearance", "train"),
                                                                ("eval/min_clearance", "eval"))),
    Panel("episode length", "decisions per episode", (("episode/steps", "train"), ("eval/steps", "eval"))),
    Panel("time to goal (eval successes)", "time to goal [s]", (("eval/time_to_goal", "eval"),)),
)
# The learner's, as each algorithm reports them: means over a chunk's updates.
SAC_PANELS = (
    Panel("critic loss (eqs. 12-13)", "J_Q: 1/2 squared TD error", (("train/critic_loss", "train"),), log=True),
    Panel("actor loss (eq. 14)", "J_pi: alpha log pi - min Q", (("train/actor_loss", "train"),)),
    Panel("entropy temperature (eq. 16)", "alpha", (("train/alpha", "train"),), log=True),
    Panel("Q values", "Q(s, a) and its target y (batch means)", (("train/q", "train"), ("train/target_q", "target"))),
)
# agents.ppo's: the clipped surrogate and the value loss of Schulman et al. (2017), eqs. 7 and 9.
PPO_PANELS = (
    Panel("policy loss (PPO eq. 7)", "-L^CLIP: clipped surrogate", (("train/policy_loss", "train"),)),
    Panel("value loss (PPO eq. 9)", "L_V: 1/2 squared error to the GAE return", (("train/value_loss", "train"),),
          log=True),
    Panel("policy entropy", "H(pi) estimate [nats]", (("train/entropy", "train"),)),
    Panel("policy change (approx. KL)", "E[(rho - 1) - log rho]", (("train/approx_kl", "train"),), log=True),
    Panel("clip fraction", "fraction with |rho - 1| > eps", (("train/clip_fraction", "train"),), ylim=(0.0, 1.0)),
)
# Every (key, title) curves.png can draw; TensorBoard's scalars hold each of them (`logs.log_scalars`).
CURVES = tuple((k, p.title) for p in PANELS + SAC_PANELS + PPO_PANELS for k, _ in p.series)


# Metrics only one algorithm reports (SAC reports an entropy too), which say whose run it is.
SAC_KEYS = ("train/critic_loss", "train/alpha", "train/q")
PPO_KEYS = ("train/policy_loss", "train/value_loss", "train/approx_kl", "train/clip_fraction")


def panels_for(runs) -> tuple:
    """The panels of `runs`: the env's (`PANELS`), then the learner panels of each algorithm
    that some run is of, by `SAC_KEYS` and `PPO_KEYS` (SAC's where no run has learned yet)."""
    def holds(keys):
        return any(k in r for rows in runs for r in rows for k in keys)

    learners = [p for p, keys in ((SAC_PANELS, SAC_KEYS), (PPO_PANELS, PPO_KEYS)) if holds(keys)] or [SAC_PANELS]
    return PANELS + sum(learners, ())


_STYLE = {"train": dict(ls="-", lw=1.2), "eval": dict(ls="--", lw=1.0, marker="o", ms=4),
          "eval_scenes": dict(ls="-.", lw=1.0, marker="s", ms=4), "target": dict(ls=":", lw=1.4),
          "curriculum": dict(ls=(0, (1, 1)), lw=1.2, drawstyle="steps-post")}
_STYLE_LABEL = {"train": "training (chunk mean)", "eval": "evaluation (deterministic), a marker each",
                "eval_scenes": "evaluation on eval_scenes (their mean)", "target": "critic target y",
                "curriculum": "curriculum: most obstacles a training layout holds"}


def training_curves(runs, path=None, labels=None, groups=None, obstacles: int | None = None):
    """Training curves vs env steps (paper Figs. 12, 15, 16): returns, success, obstacles
    passed, how episodes end (`PANELS`), and the learner's own panels: SAC's losses, alpha
    and Q values, PPO's losses, entropy and step size, or both for a grid of both
    (`panels_for`).

    `runs`: list of metric-row lists (metrics.jsonl of each run), one colour per `groups`
    label; runs sharing one are drawn as their mean with a min-max band over seeds.
    Training series are lines, evaluation series dashed with a marker at each evaluation.
    `obstacles`: the corridor's obstacle count, drawn as the obstacles panel's bound
    (`run_obstacles` reads it from a run directory).
    """
    labels = labels or [f"run {i}" for i in range(len(runs))]
    groups = groups or labels
    panels = panels_for(runs)
    ncols = 4
    nrows = -(-len(panels) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 3.0 * nrows + 0.6), layout="constrained")
    axes = axes.reshape(-1)
    colours = {g: f"C{i}" for i, g in enumerate(dict.fromkeys(groups))}
    seeds = {g: 0 for g in colours}
    styles = set()
    for ax, panel in zip(axes, panels):
        for key, kind in panel.series:
            for g, colour in colours.items():
                series = [_series(r, key) for r, gg in zip(runs, groups) if gg == g]
                series = [s for s in series if len(s[0])]
                if not series:
                    continue
                styles.add(kind)
                seeds[g] = max(seeds[g], len(series))
                # Markers at 0 and 1 of a rate drawn whole, not cut by the panel's edge.
                _seed_band(ax, series, colour, _STYLE[kind], clip_on=panel.ylim is None)
        _finish_panel(ax, panel, obstacles)
    for ax in axes[len(panels):]:
        ax.set_axis_off()
    handles = [Line2D([], [], color=c, lw=2, label=g + (f" ({seeds[g]} seeds)" if seeds[g] > 1 else ""))
               for g, c in colours.items()]
    handles += [Line2D([], [], color="0.3", label=_STYLE_LABEL[k], **_STYLE[k]) for k in _STYLE if k in styles]
    if handles:
        fig.legend(handles=handles, loc="outside upper center", ncols=min(len(handles), 6), fontsize=9, frameon=False)
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def generalisation_curves(runs, path=None, groups=None, threshold: float = 0.9):
    """Success on corridors never trained on against env steps and against wall-clock, seed
    bands per group (`training_curves`' rule): each group's mean over its runs'
    `eval_scenes` (solid, squares) beside its evaluation on the training scene (dashed), and
    `threshold` drawn. `runs`: metric-row lists of runs trained with `eval_scenes`; a run
    without them is refused by name."""
    groups = groups or [f"run {i}" for i in range(len(runs))]
    lacking = [g for rows, g in zip(runs, groups) if not any("eval_scenes/success_rate" in r for r in rows)]
    if lacking:
        raise ValueError(f"generalisation_curves: {', '.join(lacking)} evaluated on no eval_scenes "
                         "(train with --set eval_scenes=heldout)")
    fig, axes = plt.subplots(1, 2, figsize=(10.5, 3.8), layout="constrained", sharey=True)
    colours = {g: f"C{i}" for i, g in enumerate(dict.fromkeys(groups))}
    for ax, x, xlabel in zip(axes, ("env_steps", "wall_s"), ("env steps (all drones)", "wall-clock [s]")):
        for g, colour in colours.items():
            mine = [rows for rows, gg in zip(runs, groups) if gg == g]
            for key, kind in (("eval_scenes/success_rate", "eval_scenes"), ("eval/success_rate", "eval")):
                series = [t for t in (_series(rows, key, x) for rows in mine) if len(t[0])]
                if series:
                    _seed_band(ax, series, colour, _STYLE[kind], clip_on=False)
        ax.axhline(threshold, color="0.3", ls=":", lw=1)
        ax.set_xlabel(xlabel)
        ax.set_ylim(0.0, 1.0)
        ax.grid(alpha=0.3)
        if x == "env_steps":
            ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
    axes[0].set_ylabel("evaluation success rate")
    seeds = {g: groups.count(g) for g in colours}
    handles = [Line2D([], [], color=c, lw=2, label=g + (f" ({seeds[g]} seeds)" if seeds[g] > 1 else ""))
               for g, c in colours.items()]
    handles += [Line2D([], [], color="0.3", label=label, **_STYLE[k]) for k, label in
                (("eval_scenes", "held-out corridors (mean)"), ("eval", "training scene"))]
    fig.legend(handles=handles, loc="outside upper center", ncols=min(len(handles), 5), fontsize=9, frameon=False)
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def _finish_panel(ax, panel: Panel, obstacles: int | None):
    ax.set_title(panel.title, fontsize=10)
    ax.set_xlabel("env steps (all drones)")
    ax.set_ylabel(panel.ylabel)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
    ax.grid(alpha=0.3)
    if panel.total and obstacles:
        ax.axhline(obstacles, color="0.3", ls=":", lw=1)
        ax.text(0.02, obstacles, f"all {obstacles} obstacles", transform=ax.get_yaxis_transform(),
                va="bottom", fontsize=8, color="0.3")
        ax.set_ylim(0.0, obstacles * 1.12)
        ax.set_ylabel(f"{panel.ylabel} (of {obstacles})")
    if panel.ylim is not None:
        ax.set_ylim(*panel.ylim)
    drawn = [y for line in ax.lines for y in np.asarray(line.get_ydata(), float) if np.isfinite(y)]
    if panel.log and drawn and min(drawn) > 0:
        ax.set_yscale("log")
    if not drawn:
        ax.text(0.5, 0.5, "not in these metrics", transform=ax.transAxes, ha="center", va="center",
                fontsize=9, color="0.5")


def run_obstacles(run_dir) -> int | None:
    """The obstacle count of the corridor a run trained on (its scene.toml; a pool's: the most
    a layout holds), None without one."""
    p = pathlib.Path(run_dir) / "scene.toml"
    if not p.is_file():
        return None
    data = tomllib.loads(p.read_text())
    count = data.get("pool", {}).get("count")
    if count is not None:
        return int(count[1] if isinstance(count, list) else count)
    return len(data.get("obstacle", []))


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


def episode_gif(world, layout, pos, frames, path, every: int = 2, fps: int = 10,
                observes: str = "state only (the camera is shown for reference)", max_range: float | None = None,
                title: str | None = None):
    """Animated GIF of one episode: the grayscale depth camera beside the moving top and side
    views, captioned with what the policy observes (`observes`: a sensor-only policy never
    sees the camera, which is drawn only to show what lies ahead).

    pos [T, 3] (NaN after the end), frames uint8 [T, H, W] (near bright, black at
    `max_range` m and beyond, when given). The views are stretched across (not to scale):
    at a corridor's true proportions they would be thin strips beside the camera.
    """
    valid = np.isfinite(pos[:, 0])
    n = int(valid.sum())
    images = []
    fig = plt.figure(figsize=(11, 4.0), layout="constrained")
    c = world.corridor
    grid = fig.add_gridspec(2, 2, width_ratios=[1, 2.3], height_ratios=[c.width, c.height])
    ax_cam = fig.add_subplot(grid[:, 0])
    views = {"top": fig.add_subplot(grid[0, 1]), "side": fig.add_subplot(grid[1, 1])}
    marks = {}
    for view, ax in views.items():
        ax.set_ylabel(f"{view} view\n{_VIEWS[view][3]}")
        draw_corridor(ax, world, layout, view)
        ax.set_aspect("auto")
        label_obstacles(ax, world, None if layout is None else _one(layout), kinds=False)
        h, v = _VIEWS[view][:2]
        (trail,) = ax.plot([], [], color="tab:blue", lw=1, animated=True)
        (dot,) = ax.plot([], [], "o", color="tab:blue", ms=5, animated=True)
        marks[view] = (trail, dot, h, v)
    views["top"].set_xlabel("")
    views["side"].set_xlabel("y [m]  (both views stretched across: not to scale)")
    im = ax_cam.imshow(frames[0], cmap="gray", vmin=0, vmax=255, animated=True)
    ax_cam.set_axis_off()
    cam_title = ax_cam.set_title("", fontsize=9)
    cam_title.set_animated(True)
    far = f"; black: {max_range:g} m or more" if max_range is not None else ""
    ax_cam.text(0.5, -0.04, f"depth camera: near is bright{far}", transform=ax_cam.transAxes, ha="center",
                va="top", fontsize=8)
    fig.text(0.5, 0.005, f"policy observes: {observes}", ha="center", va="bottom", fontsize=10, weight="bold")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.get_layout_engine().set(rect=(0, 0.06, 1, 0.94))  # the caption's line kept clear
    cam_title.set_text(f"camera, decision {n - 1} of {n - 1}")  # the widest title the layout must fit
    # The still parts drawn once, and each frame only the camera, the trails, the dots and the
    # title over them (blitting): redrawing every tick label took most of the GIF's time.
    fig.canvas.draw()
    fig.set_layout_engine("none")
    background = fig.canvas.copy_from_bbox(fig.bbox)
    moving = [im, cam_title] + [a for trail, dot, _, _ in marks.values() for a in (trail, dot)]
    for t in list(range(0, n, every)) + [n - 1]:
        im.set_data(frames[t])
        for trail, dot, h, v in marks.values():
            trail.set_data(pos[: t + 1, h], pos[: t + 1, v])
            dot.set_data([pos[t, h]], [pos[t, v]])
        cam_title.set_text(f"camera, decision {t} of {n - 1}")
        fig.canvas.restore_region(background)
        for a in moving:
            fig.draw_artist(a)
        images.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    frames_p = _paletted(images)
    frames_p[0].save(path, save_all=True, append_images=frames_p[1:], duration=int(1000 / fps), loop=0)
    return len(frames_p)


def _one(layout):
    """One layout as a batch of one (`label_obstacles` takes a batch or None)."""
    return jax.tree.map(lambda a: np.asarray(a)[None], layout)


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
    # The nearest entry of each distinct colour, found once: the frames repeat a few thousand
    # colours over hundreds of thousands of pixels.
    def key(c):
        c = c.astype(np.int32)
        return (c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]

    keys = key(uniq)  # sorted: np.unique sorts the rows lexicographically
    if n:
        nearest = ((uniq[:, None, :].astype(np.int32) - extra[None].astype(np.int32)) ** 2).sum(-1).argmin(1)
    out = []
    for a16, m in zip(wide, coloured):
        idx = np.round(a16.mean(-1) * ((grays - 1) / 255)).astype(np.uint8)
        if n and m.any():
            idx[m] = grays + nearest[np.searchsorted(keys, key(a16[m]))]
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
        held = first.get("layout_obstacle_present")
        layouts = [types.SimpleNamespace(geom_pos=p, geom_quat=q, geom_size=z,
                                         obstacle_present=None if held is None else held[e])
                   for e, (p, q, z) in enumerate(zip(first["layout_geom_pos"], first["layout_geom_quat"],
                                                     first["layout_geom_size"]))]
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


# How each ending is drawn in `views_figure`: its trajectories' colour and the marker at
# each episode's last position (a success's is where it crossed the goal line).
OUTCOME_STYLE = {
    "success": dict(color="tab:green", marker="*", ms=12),
    "collision": dict(color="tab:red", marker="X", ms=9),
    "non-finite state": dict(color="tab:purple", marker="D", ms=7),
    "timeout": dict(color="tab:orange", marker="s", ms=7),
    "other": dict(color="tab:brown", marker="v", ms=8),
}
OBSTACLE_COLOUR = "0.6"  # grey, so that no ending's colour is read as an obstacle


def episode_layouts(world, ep: dict):
    """The layouts one scene's episodes flew (trajectories.npz's `layout_*`), batched as
    `draw_corridor` takes them, or None for a scene without ranges (its nominal layout)."""
    if not world.scene.is_family or "layout_geom_pos" not in ep:
        return None
    oy = ep.get("layout_obstacle_y")
    return types.SimpleNamespace(geom_pos=ep["layout_geom_pos"], geom_quat=ep["layout_geom_quat"],
                                 geom_size=ep["layout_geom_size"], obstacle_y=oy,
                                 obstacle_present=ep.get("layout_obstacle_present"))


def episode_outcomes(ep: dict) -> np.ndarray:
    """Each episode's ending (`report.OUTCOMES`) from trajectories.npz's flags; a file older
    than its timeout and non_finite flags calls those 'other'."""
    none = np.zeros_like(ep["success"])
    return report.outcomes(ep["success"], ep["collision"], ep.get("non_finite", none), ep.get("timeout", none))


def last_positions(pos: np.ndarray) -> np.ndarray:
    """[E, 3] each episode's last position of `pos` [E, T, 3] (NaN after its end)."""
    n = np.isfinite(pos[..., 0]).sum(axis=1)
    return pos[np.arange(pos.shape[0]), np.maximum(n - 1, 0)]


def plane_crossing(pos: np.ndarray, y: float) -> np.ndarray | None:
    """Where one trajectory [T, 3] first crosses the plane at `y` going forward, (x, z)
    interpolated between its decisions; None if it never does."""
    a, b = pos[:-1, 1], pos[1:, 1]
    hit = np.flatnonzero((a < y) & (b >= y))
    if not hit.size:
        return None
    t = hit[0]
    f = (y - a[t]) / (b[t] - a[t])
    p = pos[t] + f * (pos[t + 1] - pos[t])
    return np.array([p[0], p[2]])


def views_figure(world, ep: dict, path=None, title: str | None = None, near: float = 0.5):
    """One scene's evaluation over its corridor: the top and side views with each episode's
    trajectory coloured by how it ended and a marker where it ended (`OUTCOME_STYLE`), the
    obstacles numbered as `report.endings` names them, and the x-z cross-section of each
    obstacle whose opening those views hide (`draw.SECTION_KINDS`) with a dot where each
    episode crossed its plane and the ending marker of each that ended within `near` m of
    that obstacle's y extent.

    `ep`: one scene's trajectories.npz entries without the scene prefix (`load_eval`'s
    `arrays[scene]`, `report.npz_arrays`): `pos` [E, T, 3], the ending flags and the layouts.
    """
    pos = np.asarray(ep["pos"], float)
    outcome = episode_outcomes(ep)
    ends = last_positions(pos)
    layouts = episode_layouts(world, ep)
    each = each_layout(world, layouts)
    fig, top, side, sections = corridor_axes(world)
    for ax, view in ((top, "top"), (side, "side")):
        for i, lay in enumerate(each):
            draw_corridor(ax, world, lay, view, color=OBSTACLE_COLOUR, alpha=max(0.08, 0.7 / len(each)), bounds=i == 0)
        h, v = _VIEWS[view][:2]
        for e in range(pos.shape[0]):
            ax.plot(pos[e, :, h], pos[e, :, v], color=OUTCOME_STYLE[outcome[e]]["color"], lw=0.9, alpha=0.7)
        for o, st in OUTCOME_STYLE.items():
            sel = outcome == o
            if sel.any():
                ax.plot(ends[sel, h], ends[sel, v], ls="none", mec="k", mew=0.6, zorder=4, clip_on=False, **st)
        label_obstacles(ax, world, layouts, kinds=view == "top")
        c = world.corridor.start
        ax.plot([c[1]], [c[0] if view == "top" else c[2]], "k^", ms=6, zorder=4)
    for i, ax in sections.items():
        draw_section(ax, world, layouts, i, color=OBSTACLE_COLOUR)
        oy = np.stack([obstacle_y(world, each[e if len(each) > 1 else 0])[i] for e in range(pos.shape[0])])
        for e in range(pos.shape[0]):
            st = OUTCOME_STYLE[outcome[e]]
            p = plane_crossing(pos[e], oy[e].mean())
            if p is not None:
                ax.plot(*p, "o", color=st["color"], ms=4, mec="k", mew=0.3, zorder=3)
            if outcome[e] != "success" and oy[e, 0] - near <= ends[e, 1] <= oy[e, 1] + near:
                ax.plot(ends[e, 0], ends[e, 2], ls="none", mec="k", mew=0.6, zorder=4, clip_on=False, **st)
    top.set_xlabel("")  # the side view's, below it, names the same y; here it hid the numbers
    counts = {o: int((outcome == o).sum()) for o in OUTCOME_STYLE}
    handles = [Line2D([], [], lw=1.2, mec="k", mew=0.6, label=f"{o}: {n} of {outcome.size}",
                      **{**OUTCOME_STYLE[o], "ms": 8}) for o, n in counts.items() if n]
    handles += [Line2D([], [], ls="none", marker="^", color="k", label="start"),
                Line2D([], [], ls="--", color="tab:green", lw=1, label="goal line"),
                Patch(fc=OBSTACLE_COLOUR, alpha=0.7, label="obstacle (numbered as in the scene file)")]
    if sections:
        handles += [Line2D([], [], ls="none", marker="o", color="0.4", ms=4,
                           label="where an episode crossed the section's plane"),
                    Line2D([], [], ls="--", color="0.25", lw=0.8,
                           label=f"limit of the drone's centre (radius {world.drone_radius:g} m)")]
    fig.legend(handles=handles, loc="outside lower center", ncols=min(4, len(handles)), fontsize=8, frameon=False)
    fig.suptitle(title or f"{world.scene.name}: {outcome.size} episodes", fontsize=11)
    if path is not None:
        fig.savefig(path, dpi=120)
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


# The return-plateau rule's moving window: 100 episodes (a tenth of the paper's 1,000, Table
# 3), and at least one per drone (`plateau_window`).
PLATEAU_WINDOW = 100


def plateau_window(num_drones: int) -> int:
    """The rule's window for a run of `num_drones`: at least PLATEAU_WINDOW, and no fewer than
    the drones. Episodes in completion order come in bursts that end together, ordered by drone
    index within a step; a window of at least a drone count spans more than one step's burst,
    so that order, which says nothing of learning, barely moves the mean."""
    return max(PLATEAU_WINDOW, num_drones)


def return_plateau(episodes: list[dict], window: int = PLATEAU_WINDOW, tail: float = 0.1, rtol: float = 0.1,
                   atol: float = 0.0) -> dict | None:
    """Episodes until the training return reaches and stays on its plateau: the paper's
    convergence episode (Fig. 16: "converged at episode 557"; Figs. 12 and 15), by the rule
    of docs/training.md ("Episodes to convergence").

    `episodes`: episodes.jsonl's rows in completion order (each with `return` and
    `env_step`). N episodes, returns r_1..r_N; the moving mean m_k of r_{k-W+1}..r_k for k >= W
    (W = `window`); the plateau P, the mean return of the last ceil(`tail` N) episodes; the band
    |m_k - P| <= `rtol` |P - m_W| + `atol`, a share of the rise from the first window's mean to
    the plateau (a step response's settling band: neither the reward's offset nor its scale
    moves it). Converged at the first k >= W after which every m_j (j >= k) is in the band,
    provided that k is no later than the tail's first episode (the plateau held for at least
    the episodes it is measured over). -> {"episodes": k (the k-th row's own 1-based episode
    number where the rows carry `episode`), "env_steps": that episode's
    `env_step`, "plateau": P, "tolerance", "window"}, or None: fewer than W episodes, or not
    converged."""
    r = np.asarray([e["return"] for e in episodes], float)
    n = len(r)
    if n < window or n == 0:
        return None
    last = int(np.ceil(tail * n))
    plateau = float(np.mean(r[n - last:]))
    c = np.concatenate([[0.0], np.cumsum(r)])
    moving = (c[window:] - c[:-window]) / window  # m_k for k = W..N
    tol = rtol * abs(plateau - moving[0]) + atol
    outside = np.flatnonzero(np.abs(moving - plateau) > tol)
    k = int(outside[-1]) + window + 1 if outside.size else window  # 1-based: m_k is moving[k - W]
    if k > n - last + 1:
        return None
    # The episode's own index where the rows carry one (a resumed old run's file starts later).
    return {"episodes": int(episodes[k - 1].get("episode", k - 1)) + 1, "env_steps": episodes[k - 1]["env_step"],
            "plateau": plateau, "tolerance": float(tol), "window": window}
