"""plots: the GIF's shared palette keeps the camera's grays gray and the plot's colours true;
metrics of a run still writing are read."""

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


def test_seed_curves_cover_each_seed_only_over_the_steps_it_ran():
    """Seed a evaluates 0 at steps 1-4, seed b 0 then 1 at steps 1-2 and stops: their mean is
    0, 0.5, 0, 0 in either order (b is neither held at 1 past its end nor cuts a short)."""
    a = [{"env_steps": s, "eval/success_rate": 0.0} for s in (1, 2, 3, 4)]
    b = [{"env_steps": s, "eval/success_rate": v} for s, v in ((1, 0.0), (2, 1.0))]
    import matplotlib.pyplot as plt

    axis = [k for k, _ in plots.CURVES].index("eval/success_rate")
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
