"""plots: the GIF's shared palette keeps the camera's grays gray and the plot's colours true;
metrics of a run still writing are read; what the training curves, the views and the GIF
draw (labels, limits, markers, numbers, cross-sections, captions)."""

import json

import numpy as np
import pytest

from jaxuav.evaluation import plots

BLUE = (31, 119, 180)  # matplotlib's tab:blue, the trail's colour


def _frames():
    out = []
    for t in range(3):
        a = np.empty((40, 300, 3), np.uint8)
        a[:] = np.arange(300, dtype=np.int32)[None, :, None] * 255 // 299  # every gray level
        a[30 + t : 34 + t, 10 * t : 10 * t + 40] = BLUE
        a[:4, -20:] = (214, 39, 40)
        out.append(a)
    return out


def test_gif_frames_keep_grays_and_colours():
    frames = _frames()
    paletted = plots._paletted(frames)
    assert len({tuple(p.getpalette()) for p in paletted}) == 1  # one palette: no flicker
    for a, p in zip(frames, paletted):
        back = np.asarray(p.convert("RGB")).astype(int)
        gray = np.ptp(a.astype(int), axis=-1) == 0
        assert np.ptp(back[gray], axis=-1).max() == 0  # no tint
        assert np.abs(back[gray] - a[gray]).max() <= 1  # 192 levels: within 255 / 191 / 2
        assert np.abs(back[~gray] - a[~gray].astype(int)).max() <= 2


def test_metrics_of_a_run_still_writing_are_read(tmp_path, capsys):
    rows = [{"chunk": 0, "env_steps": 8}, {"chunk": 1, "env_steps": 16}]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"chunk": 2, "env')
    assert plots.load_metrics(tmp_path) == rows  # the line being written is left out
    assert "cut off" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="no metrics.jsonl"):
        plots.load_metrics(tmp_path / "elsewhere")


def _ppo_rows(chunks=4):
    return [{"chunk": c, "env_steps": 100 * (c + 1), "episode/return": float(c), "train/policy_loss": -0.1 * c,
             "train/value_loss": 2.0 / (c + 1), "train/entropy": 1.5 - 0.1 * c, "train/approx_kl": 0.01 * (c + 1),
             "train/clip_fraction": 0.05 * c} for c in range(chunks)]


def test_training_curves_draw_the_learner_panels_of_each_algorithm():
    """A PPO run gets PPO's loss, entropy, KL and clip panels and none of SAC's; a grid of
    both algorithms gets both sets; a run with no learner metrics yet keeps SAC's."""
    import matplotlib.pyplot as plt

    ppo, sac = _ppo_rows(), _rows()
    assert plots.panels_for([ppo]) == plots.PANELS + plots.PPO_PANELS
    assert plots.panels_for([sac, ppo]) == plots.PANELS + plots.SAC_PANELS + plots.PPO_PANELS
    assert plots.panels_for([[{"env_steps": 1, "episode/return": 0.0}]]) == plots.PANELS + plots.SAC_PANELS
    fig = plots.training_curves([ppo], obstacles=4)
    titles = [p.title for p in plots.panels_for([ppo])]
    assert [ax.get_title() for ax in fig.axes[:len(titles)]] == titles
    assert all(not ax.axison for ax in fig.axes[len(titles):])  # 13 panels on a 4 x 4 grid
    ax = fig.axes[titles.index("value loss (PPO eq. 9)")]
    np.testing.assert_allclose(ax.lines[0].get_ydata(), [2.0, 1.0, 2 / 3, 0.5])
    assert ax.get_yscale() == "log" and fig.axes[titles.index("clip fraction")].get_ylim() == (0.0, 1.0)
    np.testing.assert_allclose(fig.axes[titles.index("policy change (approx. KL)")].lines[0].get_ydata(),
                               [0.01, 0.02, 0.03, 0.04])
    plt.close(fig)
    fig = plots.training_curves([sac, ppo], groups=["SAC", "PPO"])
    both = plots.panels_for([sac, ppo])
    ax = fig.axes[[p.title for p in both].index("Q values")]
    assert [line.get_color() for line in ax.lines] == ["C0", "C0"]  # SAC's only: PPO has no Q
    plt.close(fig)
    assert {"train/policy_loss", "train/clip_fraction", "train/q"} <= {k for k, _ in plots.CURVES}


def test_generalisation_curves_against_env_steps_and_wall_clock():
    """Held-out success (eval_scenes) and the training scene's, each group's seed mean and
    band, against env steps in one panel and wall-clock in the other; a run without
    eval_scenes is refused by its group's name."""
    import matplotlib.pyplot as plt

    def rows(wall, held, train):
        return [{"env_steps": 100 * (i + 1), "wall_s": w, "eval_scenes/success_rate": h, "eval/success_rate": t}
                for i, (w, h, t) in enumerate(zip(wall, held, train))]

    a = rows([10.0, 20.0, 30.0], [0.0, 0.5, 1.0], [0.2, 0.6, 1.0])
    b = rows([12.0, 24.0, 36.0], [0.0, 0.25, 0.5], [0.0, 1.0, 1.0])
    fig = plots.generalisation_curves([a, b], groups=["fam", "fam"])
    steps, wall = fig.axes
    held, train = steps.lines[:2]
    np.testing.assert_array_equal(held.get_xdata(), [100, 200, 300])
    np.testing.assert_allclose(held.get_ydata(), [0.0, 0.375, 0.75])
    np.testing.assert_allclose(train.get_ydata(), [0.1, 0.8, 1.0])
    assert held.get_marker() == "s" and train.get_linestyle() == "--"
    band = steps.collections[0].get_paths()[0].vertices[:, 1]
    assert band.min() == 0.0 and band.max() == 1.0
    # Wall-clock: each seed over the seconds it ran, so past a's 30 s only b's points count.
    np.testing.assert_array_equal(wall.lines[0].get_xdata(), [10, 12, 20, 24, 30, 36])
    np.testing.assert_allclose(wall.lines[0].get_ydata()[-1], 0.5)
    assert steps.get_ylim() == (0.0, 1.0) and wall.get_xlabel() == "wall-clock [s]"
    assert any(np.array_equal(line.get_ydata(), [0.9, 0.9]) for line in steps.lines)  # the 90% line
    assert "fam (2 seeds)" in [t.get_text() for t in fig.legends[0].get_texts()]
    plt.close(fig)
    with pytest.raises(ValueError, match="env1 evaluated on no eval_scenes"):
        plots.generalisation_curves([a, [{"env_steps": 1, "wall_s": 1.0, "eval/success_rate": 1.0}]],
                                    groups=["fam", "env1"])


def test_seed_curves_cover_each_seed_only_over_the_steps_it_ran():
    """Seed a evaluates 0 at steps 1-4, seed b 0 then 1 at steps 1-2 and stops: their mean is
    0, 0.5, 0, 0 in either order (b is neither held at 1 past its end nor cuts a short)."""
    a = [{"env_steps": s, "eval/success_rate": 0.0} for s in (1, 2, 3, 4)]
    b = [{"env_steps": s, "eval/success_rate": v} for s, v in ((1, 0.0), (2, 1.0))]
    import matplotlib.pyplot as plt

    axis = [p.title for p in plots.PANELS].index("success")
    for runs in ([a, b], [b, a]):
        fig = plots.training_curves(runs, groups=["g", "g"])
        line = fig.axes[axis].lines[0]
        np.testing.assert_array_equal(line.get_xdata(), [1, 2, 3, 4])
        np.testing.assert_array_equal(line.get_ydata(), [0, 0.5, 0, 0])
        band = fig.axes[axis].collections[0].get_paths()[0].vertices[:, 1]
        assert band.max() == 1.0  # the band spans b's 1 at step 2 and no further
        plt.close(fig)


def test_eval_arrays_of_a_scene_named_with_dots(tmp_path):
    (tmp_path / "summary.json").write_text("{}")
    np.savez(tmp_path / "trajectories.npz", **{"cyl.v2.pos": np.zeros((1, 2, 3)), "env1.pos": np.ones((1, 2, 3))})
    arrays = plots.load_eval(tmp_path)["arrays"]
    assert sorted(arrays) == ["cyl.v2", "env1"] and arrays["cyl.v2"]["pos"].shape == (1, 2, 3)


def test_family_trajectories_are_drawn_over_the_layouts_flown():
    import jax
    import matplotlib.pyplot as plt

    from jaxuav.sim import scene as sc

    world = sc.load_world("scenes/random.toml")
    assert world.scene.is_family
    layouts = jax.vmap(world.sample_layout)(jax.random.split(jax.random.PRNGKey(0), 2))
    arrays = {"pos": np.zeros((2, 3, 3)), **{f"layout_{k}": np.asarray(getattr(layouts, k))
                                               for k in ("geom_pos", "geom_quat", "geom_size")}}
    fig = plots.compare_trajectories({"p": {"arrays": {"random": arrays}}}, "random", world=world)
    drawn = [p.get_xy() for p in fig.axes[0].patches]
    want_ax = plt.figure().add_subplot()
    for i in range(2):
        plots.draw_corridor(want_ax, world, jax.tree.map(lambda a: a[i], layouts), "top")
    want = [p.get_xy() for p in want_ax.patches]
    assert len(drawn) == len(want) > 0
    for a, b in zip(drawn, want):
        np.testing.assert_allclose(a, b, atol=1e-6)
    # The views of a file without each layout's obstacle extents (older than them) find them
    # from the primitives: the window's section spans the two layouts' planes.
    flags = {k: np.zeros(2, np.float32) for k in ("success", "collision")}
    fig = plots.views_figure(world, {**arrays, **flags})
    mid = np.asarray(layouts.obstacle_y)[:, 2].mean(-1)
    assert [ax.get_title() for ax in fig.axes[2:] if ax.axison] == [
        f"obstacle 3 (window): x-z at y = {mid.min():.1f} to {mid.max():.1f} m"]
    assert [t.get_text() for t in fig.legends[0].get_texts()][0] == "other: 2 of 2"
    plt.close("all")


def test_notebook_paths_are_found_from_the_repository_root(tmp_path, monkeypatch):
    """From another directory (a notebook runs in notebooks/), a path relative to the
    repository's root is found there; a missing run or evaluation is named in one line."""
    monkeypatch.chdir(tmp_path)
    rows = plots.load_metrics("tests/data/run_v1")
    assert rows and rows[-1]["env_steps"] == 40
    assert plots.repo_path("tests/data/run_v1").is_absolute()
    assert plots.repo_path("elsewhere/run") == plots.pathlib.Path("elsewhere/run")
    with pytest.raises(FileNotFoundError, match=r"^runs/none: no metrics.jsonl there \(a run directory of train.py"):
        plots.load_metrics("runs/none")
    with pytest.raises(FileNotFoundError, match=r"^eval/none: no eval.py output there"):
        plots.load_eval("eval/none")


def test_evaluations_of_different_scenes_are_compared_on_the_common_ones():
    """Evaluations that flew different scenes compare on the scenes all flew; one that was
    not flown by every policy is refused by name, not with a KeyError."""
    pos = {"pos": np.zeros((1, 3, 3))}
    evals = {"a": {"arrays": {"env1": pos, "env2": pos}}, "b": {"arrays": {"env2": pos, "env3": pos}}}
    assert plots.common_scenes(evals) == ["env2"]
    with pytest.raises(ValueError, match=r"scene 'env1' was not flown by b \(flew env2, env3\); scenes flown by all: \['env2'\]"):
        plots.compare_trajectories(evals, "env1")
    with pytest.raises(ValueError, match="scene 'env3' was not flown by a"):
        plots.compare_series(evals, "env3", "pos")


def _rows(chunks=12, every=3):
    """Metrics rows of a run of `chunks` chunks of 100 env steps, evaluated every `every`."""
    rows = []
    for c in range(chunks):
        r = {"chunk": c, "env_steps": 100 * (c + 1), "episode/return": float(c), "episode/success": c / 20,
             "episode/obstacles_passed": c / 4, "train/critic_loss": 1.0 / (c + 1), "train/actor_loss": -float(c),
             "train/alpha": 0.2 / (c + 1), "train/q": 0.5 * c, "train/target_q": 0.5 * c + 0.1,
             "train/entropy": -3.0}  # SAC reports one too: its panels stay SAC's alone
        if (c + 1) % every == 0:
            r.update({"eval/success_rate": 0.0 if c < 6 else 0.25, "eval/obstacles_passed": c / 3})
        rows.append(r)
    return rows


def test_training_curves_label_every_panel_and_mark_each_evaluation():
    import matplotlib.pyplot as plt

    rows = _rows()
    rows[4]["chunk/episodes"] = 0.0  # no episode ended in chunk 4: its episode means are no values
    fig = plots.training_curves([rows], obstacles=4)
    assert plots.panels_for([rows]) == plots.PANELS + plots.SAC_PANELS
    panels = {p.title: ax for p, ax in zip(plots.panels_for([rows]), fig.axes)}
    assert len(panels) == 12
    for p, ax in zip(plots.panels_for([rows]), fig.axes):
        assert ax.get_xlabel() == "env steps (all drones)" and ax.get_ylabel() == (
            f"{p.ylabel} (of 4)" if p.total else p.ylabel), p.title
    for title in ("success", "first obstacle passed", "collisions"):
        assert panels[title].get_ylim() == (0.0, 1.0), title  # rates on [0, 1], never autoscaled
    train, evals = panels["success"].lines
    assert train.get_marker() == "None" and 500 not in train.get_xdata() and len(train.get_xdata()) == 11
    assert len(panels["Q values"].lines[0].get_xdata()) == 12  # the learner's are the chunk's updates'
    from jaxuav.training import logs

    assert sorted(logs.scalars(rows[4])) == ["chunk/episodes", "train/actor_loss", "train/alpha",
                                             "train/critic_loss", "train/entropy", "train/q", "train/target_q"]
    assert evals.get_marker() == "o" and evals.get_linestyle() == "--"
    np.testing.assert_array_equal(evals.get_xdata(), [300, 600, 900, 1200])
    np.testing.assert_array_equal(evals.get_ydata(), [0, 0, 0.25, 0.25])
    # The obstacles passed against the corridor's 4, drawn and named.
    ax = panels["obstacles passed"]
    assert any(np.array_equal(line.get_ydata(), [4, 4]) for line in ax.lines)
    assert "all 4 obstacles" in [t.get_text() for t in ax.texts] and ax.get_ylim()[1] > 4
    assert panels["critic loss (eqs. 12-13)"].get_yscale() == "log" == panels["entropy temperature (eq. 16)"].get_yscale()
    assert panels["actor loss (eq. 14)"].get_yscale() == "linear"
    q, target = panels["Q values"].lines
    np.testing.assert_allclose(target.get_ydata() - q.get_ydata(), 0.1)
    assert target.get_linestyle() == ":"
    # A panel whose metric the rows lack says so rather than standing empty.
    assert [t.get_text() for t in panels["time to goal (eval successes)"].texts] == ["not in these metrics"]
    assert [t.get_text() for t in fig.legends[0].get_texts()] == [
        "run 0", "training (chunk mean)", "evaluation (deterministic), a marker each", "critic target y"]
    plt.close(fig)


# Three obstacles, two of them (a window and an arch) with an opening neither view shows.
OPENINGS = """
name = "openings"
[corridor]
length = 10.0
width = 3.0
height = 2.0
goal_y = 8.0
start = [0.0, 0.0, 1.0]

[[obstacle]]
kind = "cylinder"
y = 2.0
x = 1.0
radius = 0.3

[[obstacle]]
kind = "window"
y = 5.0
center = [0.0, 1.0]
size = [0.8, 0.8]
depth = 0.4

[[obstacle]]
kind = "arch"
y = 7.0
width = 1.0
height = 1.0
depth = 0.3
"""


@pytest.fixture(scope="module")
def openings():
    from jaxuav.sim import scene as sc

    return sc.compile(sc.loads(OPENINGS, "openings.toml"))


def _episodes():
    """A success straight down the middle (x 0, z 1), a collision just short of the window
    at (0.9, 4.7, 1.6), and a timeout hovering at (-0.5, 1, 1): pos [3, 20, 3], NaN after."""
    pos = np.full((3, 20, 3), np.nan)
    pos[0, :, 1] = np.linspace(0.0, 8.0, 20)
    pos[0, :, 0], pos[0, :, 2] = 0.0, 1.0
    pos[1, :10] = np.linspace([0.0, 0.0, 1.0], [0.9, 4.7, 1.6], 10)
    pos[2, :5] = np.linspace([0.0, 0.0, 1.0], [-0.5, 1.0, 1.0], 5)
    flags = {"success": [1, 0, 0], "collision": [0, 1, 0], "timeout": [0, 0, 1], "non_finite": [0, 0, 0]}
    return {"pos": pos, **{k: np.asarray(v, np.float32) for k, v in flags.items()}}


def test_views_number_the_obstacles_as_the_endings_do_and_cut_the_openings(openings):
    import types

    import matplotlib.pyplot as plt

    from jaxuav.evaluation import report

    world, ep = openings, _episodes()
    fig = plots.views_figure(world, ep)
    top, side, *sections = fig.axes
    assert [t.get_text() for t in top.texts] == ["1 cylinder", "2 window", "3 arch"]
    assert [t.get_text() for t in side.texts] == ["1", "2", "3"]
    # One cross-section per obstacle with an opening, named as the endings name them.
    cut = [ax for ax in sections if ax.axison]
    assert [ax.get_title() for ax in cut] == ["obstacle 2 (window): x-z at y = 5.0 m", "obstacle 3 (arch): x-z at y = 7.0 m"]
    n = np.isfinite(ep["pos"][:, :, 0]).sum(1)
    rec = {"final": {"episode/success": ep["success"], "episode/collision": ep["collision"],
                     "episode/timeout": ep["timeout"], "episode/obstacles_passed": np.array([3.0, 1.0, 0.0])},
           "pos": ep["pos"][:, 1:], "end_step": n - 2,
           "layouts": types.SimpleNamespace(obstacle_y=np.broadcast_to(world.nominal.obstacle_y, (3, 3, 2)))}
    crash = next(r for r in report.endings(rec, world.scene) if r["outcome"] == "collision")
    assert "before obstacle 2 (window)" in report.ending_line("openings", crash, 3)
    # The window's cut: open at its centre, solid beside it.
    window = cut[0]
    alpha = window.images[0].get_array()[..., 3]
    x = np.linspace(-1.5, 1.5, alpha.shape[1] + 1)[:-1] + 1.5 / alpha.shape[1]
    z = np.linspace(0.0, 2.0, alpha.shape[0] + 1)[:-1] + 1.0 / alpha.shape[0]
    assert alpha[np.abs(z - 1.0).argmin(), np.abs(x).argmin()] == 0.0
    assert alpha[np.abs(z - 1.0).argmin(), np.abs(x + 1.2).argmin()] == pytest.approx(0.9)
    # Where each episode ended, by its marker; the success crossed the window's plane at (0, 1)
    # and the collision, 0.1 m short of the window, is marked in its section too.
    def marked(ax, marker):
        return [np.c_[line.get_xdata(), line.get_ydata()] for line in ax.lines if line.get_marker() == marker]

    (star,), (x_mark,), (square,) = (marked(top, m) for m in ("*", "X", "s"))
    np.testing.assert_allclose(star, [[8.0, 0.0]])
    np.testing.assert_allclose(x_mark, [[4.7, 0.9]])
    np.testing.assert_allclose(square, [[1.0, -0.5]])
    np.testing.assert_allclose(marked(side, "X")[0], [[4.7, 1.6]])
    np.testing.assert_allclose(np.concatenate(marked(window, "o")), [[0.0, 1.0]], atol=1e-9)
    np.testing.assert_allclose(np.concatenate(marked(window, "X")), [[0.9, 1.6]])
    assert marked(cut[1], "X") == []  # the arch is 2 m further on
    assert [t.get_text() for t in fig.legends[0].get_texts()] == [
        "success: 1 of 3", "collision: 1 of 3", "timeout: 1 of 3", "start", "goal line",
        "obstacle (numbered as in the scene file)", "where an episode crossed the section's plane",
        "limit of the drone's centre (radius 0.25 m)"]
    plt.close(fig)


def test_episode_gif_shows_both_views_and_says_what_the_policy_observes(openings, tmp_path, monkeypatch):
    from PIL import Image as PILImage

    figures = []
    close = plots.plt.close
    monkeypatch.setattr(plots.plt, "close", lambda fig=None: figures.append(fig))
    pos = _episodes()["pos"][1, :10]
    frames = np.zeros((10, 8, 12), np.uint8)
    n = plots.episode_gif(openings, None, pos, frames, tmp_path / "e.gif", every=4, observes="state only",
                          title="openings: episode 1")
    assert n == len([0, 4, 8, 9]) == PILImage.open(tmp_path / "e.gif").n_frames
    (fig,) = figures
    cam, top, side = fig.axes
    assert (top.get_ylabel(), side.get_ylabel()) == ("top view\nx [m]", "side view\nz [m]")
    assert "policy observes: state only" in [t.get_text() for t in fig.texts]
    assert fig.get_suptitle() == "openings: episode 1"
    trail = side.lines[-2]  # the side view's trail, at the last frame: y and z of every step
    np.testing.assert_allclose(np.c_[trail.get_xdata(), trail.get_ydata()], pos[:, [1, 2]])
    close(fig)
