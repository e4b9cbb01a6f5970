"""eval.py end to end (expert and a tiny trained checkpoint), its errors, and the notebooks."""

import dataclasses
import json
import pathlib

import jax
import numpy as np
import pytest

from jaxuav.training import config as C
from jaxuav.training import program as T
from jaxuav.training import runner

from probe_envs import SHORT_SCENE as SHORT
from repo_scripts import script

ROOT = pathlib.Path(__file__).resolve().parent.parent
# A second corridor for the expert's suite: SHORT with a sphere after the cylinder.
TWO = SHORT.replace('name = "short"', 'name = "two"') + """
[[obstacle]]
kind = "sphere"
pos = [-0.5, 5.5, 1.5]
radius = 0.4
"""


@pytest.fixture(scope="module")
def outputs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval")
    scene = tmp / "short.toml"
    scene.write_text(SHORT)
    # The default agent (MLP-SAC) at tiny sizes, without the cpu preset's demonstrations
    # (tests/test_train.py checks those; here they would only add the expert's compile). eval.py
    # on a GTrXL-SAC run (its memory carried through the rollout) is checked on tests/data/run_v1
    # in tests/test_config.py.
    # Euler: nothing here checks the flight's accuracy, and every program with an env step in it
    # compiles faster than with RK4.
    # A suite of two corridors, SHORT and TWO: the run evaluates on it beside its own scene
    # (SHORT again), and the expert flies it.
    # A privileged critic (net.critic_obs): eval.py, its sweeps and load_policy read the run as
    # any other, the actor's observation alone (test_load_policy_reads_the_policy_item_alone...).
    suite = tmp / "suite"
    suite.mkdir()
    (suite / "short.toml").write_text(SHORT)
    (suite / "two.toml").write_text(TWO)
    (suite / "notes.md").write_text("not a scene: the suite is its .toml files")
    cfg = C.preset("cpu", scene=str(scene), num_drones=4, total_steps=4 * 20 * 2, random_steps=40, demos=0,
                   replay_size=4 * 64, iters_per_chunk=20, eval_every=1, eval_episodes=4,
                   env=dict(max_steps=40, integrator="Euler"),
                   net=dict(mlp_hidden=16, critic_obs="privileged"), sac=dict(batch_size=8), eval_scenes=(str(suite),))
    runner.fit(cfg, tmp / "run")
    ev = script("eval")
    assert ev.main([str(tmp / "run"), "--episodes", "3", "--out", str(tmp / "agent")]) == 0
    # The expert flies with Euler too (--integrator; its default is RK4, the env's).
    assert ev.main(["--policy", "expert", "--suite", str(suite), "--episodes", "3", "--max-steps", "60",
                    "--integrator", "Euler", "--out", str(tmp / "expert")]) == 0
    return tmp


@pytest.mark.slow
def test_eval_records_the_checkpoint_it_restored(outputs):
    """A checkpoints/best or step directory names its own checkpoint whatever --which says, and
    the summary records that one; a run directory takes --which's."""
    from jaxuav.training import checkpoint as ckpt

    restored = script("eval").restored_checkpoint
    run = outputs / "run"
    best = ckpt.resolve(run, "best")
    last = ckpt.resolve(run, "last")
    assert restored(run, "best") == ("best", best[0] / str(best[1]))
    assert restored(run, "last") == ("last", last[0] / str(last[1]))
    assert restored(run / "checkpoints" / "best", "last") == ("best", best[0] / str(best[1]))
    assert restored(last[0] / str(last[1]), "best") == ("last", last[0] / str(last[1]))
    # The run learned from batches half of which were its two expert episodes.
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["chunk/learning_fraction"] > 0 and np.isfinite(rows[-1]["train/critic_loss"])
    s = json.loads((outputs / "agent" / "summary.json").read_text())
    assert s["meta"]["which"] == "best" and s["meta"]["restored"] == str(best[0] / str(best[1]))


@pytest.mark.slow
def test_training_evaluates_on_its_eval_scenes_beside_its_own(outputs, tmp_path):
    """The run's eval_scenes (a suite: SHORT, its own corridor, and TWO) are flown at every
    evaluation with the evaluation's key: SHORT's rows equal the training scene's own
    evaluation, the means are over both corridors (TWO's share of its two obstacles), the
    checkpoint keeps their texts for a resume, and curves.png draws their mean."""
    from jaxuav.evaluation import plots
    from jaxuav.training import checkpoint as ckpt

    run = outputs / "run"
    rows = [r for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if "eval/success_rate" in r]
    assert len(rows) == 2
    for r in rows:
        for k in ("success_rate", "obstacles_passed", "collision"):
            assert r[f"eval_scenes/short/{k}"] == r[f"eval/{k}"], k
        for k in ("success_rate", "collision"):
            assert r[f"eval_scenes/{k}"] == pytest.approx((r[f"eval_scenes/short/{k}"] + r[f"eval_scenes/two/{k}"]) / 2)
        share = (r["eval_scenes/short/obstacles_passed"] / 1 + r["eval_scenes/two/obstacles_passed"] / 2) / 2
        assert r["eval_scenes/obstacles_passed_share"] == pytest.approx(share)
        assert 0.0 < r["time/eval_scenes_s"] < r["time/eval_s"]
    meta = ckpt.read_meta(run, "last")
    assert meta["eval_scenes_toml"] == {"short": SHORT, "two": TWO}
    assert meta["eval"]["eval_scenes/two/success_rate"] == rows[-1]["eval_scenes/two/success_rate"]
    # What a resume evaluates on: the copies, whatever became of the files.
    again = T.load_eval_scenes(C.from_dict(meta["config"]), meta["eval_scenes_toml"])
    assert list(again) == ["short", "two"] and [len(s.obstacles) for s, _ in again.values()] == [1, 2]
    fig = plots.training_curves([rows], labels=["run"])
    success = next(ax for ax in fig.axes if ax.get_title() == "success")
    drawn = [(list(line.get_xdata()), list(line.get_ydata())) for line in success.lines]
    assert ([r["env_steps"] for r in rows], [r["eval_scenes/success_rate"] for r in rows]) in drawn
    assert ([r["env_steps"] for r in rows], [r["eval/success_rate"] for r in rows]) in drawn


@pytest.mark.slow
def test_eval_resolves_the_checkpoint_once(outputs, monkeypatch):
    """The run directory is looked up once; the config, the weights and the output folder's
    name all come from that one step directory (a run still saving could otherwise have them
    read from two steps)."""
    from jaxuav.training import checkpoint as ckpt

    seen = []
    resolve = ckpt.resolve
    monkeypatch.setattr(ckpt, "resolve", lambda path, which="best": seen.append(pathlib.Path(path)) or resolve(path, which))
    run = outputs / "run"
    d, step = resolve(run, "last")
    assert script("eval").main([str(run), "--which", "last", "--episodes", "1", "--no-gif", "--max-steps", "5"]) == 0
    assert seen[0] == run and set(seen[1:]) == {d / str(step)} and len(seen) > 1
    assert (run / "eval" / f"last-{step}-1ep-5steps" / "summary.json").exists()


@pytest.mark.slow
def test_train_cli_names_the_best_checkpoint_when_it_is_not_the_last(outputs):
    """train.py's closing lines name the best evaluation when a later one is the run's last,
    and say nothing more when the last is the best."""
    from jaxuav.training import checkpoint as ckpt

    run = outputs / "run"
    meta = ckpt.read_meta(run, "best")
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    best_row = next(r for r in rows if r["env_steps"] == meta["env_steps"])
    assert best_row["eval/success_rate"] == meta["eval"]["eval/success_rate"]
    best_line = script("train")._best_line
    assert best_line(run, best_row) == ""
    line = best_line(run, {**best_row, "env_steps": meta["env_steps"] + 160})
    assert line.startswith(f"best: eval success {best_row['eval/success_rate']:.2f}, first obstacle passed in "
                           f"{best_row['eval/first_obstacle_rate']:.0%}")
    assert f"at {meta['env_steps']} env steps; kept in {run / 'checkpoints' / 'best'}" in line
    assert best_line(outputs / "no_such_run", best_row) == ""


def test_endings_group_episodes_by_outcome_and_next_obstacle():
    """Four hand-made episodes on env1 (cylinder, beam, window, S-curve): two collide after the
    beam (so before obstacle 3, the window), one reaches the goal, one times out after the
    cylinder; each row has the mean and range of its episodes' positions at their end step.
    The same scene listed in reverse names the same obstacles by their new places in the file:
    obstacles count by far edge, not by the file's order."""
    import dataclasses
    import types

    from jaxuav.evaluation import report as evaluate
    from jaxuav.sim import scene as sc

    pos = np.zeros((4, 3, 3), np.float32)
    pos[0, 1] = [0.1, 23.7, 2.5]
    pos[1, 2] = [0.0, 23.8, 2.4]
    pos[2, 2] = [-1.0, 35.1, 1.0]
    pos[3, 2] = [1.0, 15.0, 1.0]
    end_step = np.array([1, 2, 2, 2])  # episode 0 ended a step early, frozen at t = 1 after that
    final = {"episode/success": np.array([0, 0, 1, 0.0]), "episode/collision": np.array([1, 1, 0, 0.0]),
             "episode/timeout": np.array([0, 0, 0, 1.0]), "episode/obstacles_passed": np.array([2, 2, 4, 1.0])}
    env1 = sc.load("scenes/env1.toml")
    obstacle_y = np.asarray(sc.compile(env1).nominal.obstacle_y)
    assert np.all(np.diff(obstacle_y[:, 1]) > 0)  # env1 lists its obstacles by y
    layouts = types.SimpleNamespace(obstacle_y=np.broadcast_to(obstacle_y, (4,) + obstacle_y.shape))
    rec = {"pos": pos, "end_step": end_step, "final": final, "layouts": layouts}
    rows = evaluate.endings(rec, env1)
    assert rows[0] == {"outcome": "collision", "episodes": 2, "obstacles_passed": 2, "next_obstacle": 3,
                       "next_kind": "window", "end_mean": [0.05, 23.75, 2.45], "end_min": [0.0, 23.7, 2.4],
                       "end_max": [0.1, 23.8, 2.5]}
    assert rows[1] == {"outcome": "success", "episodes": 1, "obstacles_passed": 4, "next_obstacle": None,
                       "next_kind": None, "end_mean": [-1.0, 35.1, 1.0], "end_min": [-1.0, 35.1, 1.0],
                       "end_max": [-1.0, 35.1, 1.0]}
    assert rows[2]["outcome"] == "timeout" and rows[2]["next_obstacle"] == 2 and rows[2]["next_kind"] == "beam"
    assert rows[2]["end_mean"] == [1.0, 15.0, 1.0]
    reversed_scene = dataclasses.replace(env1, obstacles=env1.obstacles[::-1])
    rev = {**rec, "layouts": types.SimpleNamespace(obstacle_y=layouts.obstacle_y[:, ::-1])}
    by_place = {(r["outcome"], r["next_obstacle"], r["next_kind"]) for r in evaluate.endings(rev, reversed_scene)}
    assert by_place == {("collision", 2, "window"), ("success", None, None), ("timeout", 3, "beam")}
    assert evaluate.ending_line("env1", rows[0], 4) == (
        "env1: 2 of 4 ended in a collision before obstacle 3 (window), at x 0.05, y 23.75, z 2.45 on average")
    assert evaluate.ending_line("env1", rows[1], 4).startswith("env1: 1 of 4 ended in a success after the last obstacle")
    # An episode ended by a NaN action or state is its own outcome, not a timeout or "other".
    nan_rec = {**rec, "final": {**final, "episode/timeout": np.zeros(4), "episode/non_finite": np.array([0, 0, 0, 1.0])}}
    (row,) = [r for r in evaluate.endings(nan_rec, env1) if r["outcome"] == "non-finite state"]
    assert row["episodes"] == 1 and row["next_obstacle"] == 2 and row["end_mean"] == [1.0, 15.0, 1.0]
    assert evaluate.ending_line("env1", row, 4).startswith("env1: 1 of 4 ended in a non-finite state before obstacle 2")


def test_jerk_leaves_out_the_partial_last_step_of_a_terminated_episode():
    """Constant acceleration 1 m/s^2 along y, decisions of 0.2 s, the goal crossed a quarter of
    the way into the third: 0, 0.2, 0.4, then 0.45 m/s. Over whole decisions the jerk is 0;
    the last change taken as a decision's would add |0.25 - 1| / 0.2 = 3.75 m/s^3."""
    import types

    from jaxuav.evaluation import report as evaluate
    from jaxuav.sim import scene as sc

    vy = np.array([0.2, 0.4, 0.45, 7.0], np.float32)  # the fourth step is past the end
    vel = np.zeros((1, 4, 3), np.float32)
    vel[0, :, 1] = vy
    quat = np.tile(np.array([1, 0, 0, 0], np.float32), (1, 4, 1))
    one = lambda v: np.array([v], np.float32)  # noqa: E731
    rec = {"pos": np.zeros((1, 4, 3), np.float32), "vel": vel, "quat": quat, "pos0": np.zeros((1, 3), np.float32),
           "vel0": np.zeros((1, 3), np.float32), "quat0": quat[:, 0], "valid": np.array([[1, 1, 1, 0]], bool),
           "done": np.array([[0, 0, 1, 1]], np.float32), "truncation": np.zeros((1, 4), np.float32),
           "end_step": np.array([2]),
           "final": {"episode/success": one(1), "episode/collision": one(0), "episode/timeout": one(0),
                     "episode/time_to_goal": one(0.45), "episode/path_length": one(0.1),
                     "episode/min_clearance": one(1.0), "episode/obstacles_passed": one(0), "episode/return": one(1)},
           "layouts": types.SimpleNamespace(obstacle_y=np.zeros((1, 0, 2), np.float32))}
    env1 = dataclasses.replace(sc.load("scenes/env1.toml"), obstacles=())
    env = types.SimpleNamespace(decision_dt=0.2, world=types.SimpleNamespace(scene=env1, is_pool=False))
    assert evaluate.summarize(rec, env)["mean_jerk_mps3"] == pytest.approx(0.0, abs=1e-4)
    truncated = {**rec, "truncation": np.array([[0, 0, 1, 0]], np.float32),  # a whole last decision
                 "final": {**rec["final"], "episode/success": one(0), "episode/timeout": one(1)}}
    assert evaluate.summarize(truncated, env)["mean_jerk_mps3"] == pytest.approx(3.75 / 2, rel=1e-4)


def test_the_gif_caption_says_what_the_policy_observes():
    import types

    from jaxuav.sim.camera import Camera

    observes = script("eval").observes
    cam = Camera(height=72, width=128)

    def env(obs, encoder=None):
        return types.SimpleNamespace(config=types.SimpleNamespace(obs=obs, camera=cam), encoder=encoder)

    state = "state S1 (position, velocity, attitude)"
    assert observes(env("sensor")) == f"{state} only; the camera is drawn for reference, the policy never sees it"
    assert observes(env("multimodal")) == f"{state} + this depth image (72 x 128)"
    assert observes(env("multimodal", types.SimpleNamespace(latent=16))) == (
        f"{state} + a 16-value encoder latent of this depth image (72 x 128)")


@pytest.mark.slow
@pytest.mark.parametrize("which", ["agent", "expert"])
def test_eval_writes_every_file(outputs, which):
    d = outputs / which
    for f in ("summary.json", "trajectories.npz", "short_views.png", "short_position.png", "short_velocity.png",
              "short_attitude.png", "short_episode.gif"):
        assert (d / f).stat().st_size > 0, f
    s = json.loads((d / "summary.json").read_text())
    row = s["scenes"]["short"]
    for k in ("success_rate", "collision_rate", "timeout_rate", "time_to_goal_mean_s", "time_to_goal_p95_s",
              "path_length_mean_m", "mean_speed_mps", "min_clearance_m", "mean_jerk_mps3", "roll_std_deg",
              "pitch_std_deg", "obstacles_passed_mean"):
        assert k in row, k
    assert row["episodes"] == 3
    assert row["non_finite_rate"] == 0.0
    assert abs(row["success_rate"] + row["collision_rate"] + row["timeout_rate"] + row["non_finite_rate"]
               + row["other_termination_rate"] - 1) < 1e-6
    z = np.load(d / "trajectories.npz")
    steps = 40 if which == "agent" else 60
    assert z["short.pos"].shape == (3, steps + 1, 3) and z["short.euler"].shape == (3, steps + 1, 3)
    assert z["short.command"].shape == (3, steps, 3) and z["short.reward_terms"].shape == (3, steps, 5)
    assert z["short.done"].shape == (3, steps)
    # Steps past an episode's end are blank, and each episode is done exactly once.
    valid = z["short.valid"]
    for f in ("command", "reward", "reward_terms", "clearance"):
        assert np.all(np.isnan(z[f"short.{f}"][~valid])) and np.all(np.isfinite(z[f"short.{f}"][valid])), f
    assert np.all(z["short.done"][~valid] == 0) and np.all(z["short.done"].sum(axis=1) <= 1)
    assert z["short.layout_geom_pos"].shape[:1] == z["short.layout_geom_size"].shape[:1] == (3,)
    if which == "agent":
        from jaxuav.training import checkpoint as ckpt

        assert s["meta"]["env_steps"] == ckpt.read_meta(outputs / "run", "best")["env_steps"]
        assert s["meta"]["config"]["net"]["arch"] == "mlp" and s["meta"]["which"] == "best"
    else:
        assert row["success_rate"] == 1.0 and s["meta"]["integrator"] == "Euler"
    # TensorBoard: the summary's numbers and the figures, at the checkpoint's env steps.
    if (d / "tb").is_dir():  # tensorboardX installed
        import tb_events
        from PIL import Image

        step = s["meta"].get("env_steps") or 0
        assert tb_events.scalars(d / "tb")["short/success_rate"] == {step: row["success_rate"]}
        images = {}
        for name in s["scenes"]:  # the expert's: both corridors of its suite
            w, h = Image.open(d / f"{name}_views.png").size
            images |= {f"{name}/views": {step: (h, w, 3)}, f"{name}/last_camera_frame": {step: (72, 128, 3)}}
        assert len(images) == (2 if which == "agent" else 4)
        assert tb_events.images(d / "tb") == images
    # Every episode in exactly one endings row, ending where its recorded path ends.
    assert sum(e["episodes"] for e in row["endings"]) == 3
    ends = np.array([p[np.isfinite(p[:, 0])][-1] for p in z["short.pos"]])
    for e in row["endings"]:
        assert np.all(np.array(e["end_min"]) <= np.array(e["end_mean"]) + 1e-6)
        assert np.all(np.array(e["end_mean"]) <= np.array(e["end_max"]) + 1e-6)
    # The rows part the episodes, so their ranges together span the recorded ends.
    np.testing.assert_allclose(np.min([e["end_min"] for e in row["endings"]], axis=0), ends.min(axis=0), atol=1e-3)
    np.testing.assert_allclose(np.max([e["end_max"] for e in row["endings"]], axis=0), ends.max(axis=0), atol=1e-3)
    if which == "expert":
        assert row["endings"] == [{**row["endings"][0], "outcome": "success", "episodes": 3, "next_obstacle": None,
                                   "next_kind": None}]
    # path length over the successful episodes, from the recorded positions
    ok = z["short.success"] > 0
    steps_len = np.nansum(np.linalg.norm(np.diff(z["short.pos"], axis=1), axis=-1), axis=1)
    if ok.any():
        assert row["path_length_mean_m"] == pytest.approx(steps_len[ok].mean(), rel=1e-4)
    else:
        assert row["path_length_mean_m"] is None


@pytest.mark.slow
def test_eval_suite_table_agrees_with_its_summary(outputs):
    """The expert's suite of two corridors (one obstacle, two): suite.json's rows are
    summary.json's figures, each with its corridor's obstacle count; the mean row is their
    mean; suite.md holds the same rows; and each corridor has its views."""
    d = outputs / "expert"
    summary = json.loads((d / "summary.json").read_text())
    table = json.loads((d / "suite.json").read_text())
    assert summary["meta"]["suite"] == {"name": "suite", "path": str(outputs / "suite")}
    assert (table["name"], table["policy"], table["episodes"]) == ("suite", "expert", 3)
    rows = table["corridors"]
    assert [r["corridor"] for r in rows] == ["short", "two"] == list(summary["scenes"])
    for r, total in zip(rows, (1, 2)):
        s = summary["scenes"][r["corridor"]]
        assert r["obstacles"] == s["obstacles"] == total
        for k in ("success_rate", "collision_rate", "timeout_rate", "obstacles_passed_mean", "time_to_goal_mean_s"):
            assert r[k] == s[k], k
        assert r["other_rate"] == pytest.approx(1 - s["success_rate"] - s["collision_rate"] - s["timeout_rate"])
        assert r["obstacles_passed_share"] == pytest.approx(s["obstacles_passed_mean"] / total)
        assert (d / f"{r['corridor']}_views.png").stat().st_size > 0
    assert [r["success_rate"] for r in rows] == [1.0, 1.0]  # the expert clears both in 60 decisions
    for k in ("success_rate", "collision_rate", "timeout_rate", "other_rate", "obstacles_passed_mean", "obstacles",
              "obstacles_passed_share", "time_to_goal_mean_s"):
        assert table["mean"][k] == pytest.approx(np.mean([r[k] for r in rows])), k
    assert table["mean"]["obstacles"] == 1.5 and table["mean"]["time_to_goal_corridors"] == 2
    md = (d / "suite.md").read_text().splitlines()
    assert md[0] == "# Suite suite: expert, 3 episodes per corridor"
    assert [ln.split(" | ")[0] for ln in md[4:]] == ["| short", "| two", "| **mean**"]
    assert md[5].split(" | ")[5:7] == [f"{rows[1]['obstacles_passed_mean']:.2f} of 2", "100%"]


@pytest.mark.slow
def test_eval_flies_the_runs_own_scene_into_a_folder_per_choice(outputs, tmp_path, capsys):
    import shutil

    from jaxuav.training import checkpoint as ckpt

    run = tmp_path / "run"
    shutil.copytree(outputs / "run", run)
    assert (run / "scene.toml").read_text() == SHORT == ckpt.read_meta(run, "best")["scene_toml"]
    step = ckpt.read_meta(run, "best")["env_steps"]
    ev = script("eval")
    scene = outputs / "short.toml"
    moved = outputs / "short.moved"
    scene.rename(moved)  # the file the config names is gone: the checkpoint's copy is flown
    try:
        assert ev.main([str(run), "--episodes", "3", "--no-gif"]) == 0
    finally:
        moved.rename(scene)
    row = json.loads((run / "eval" / f"best-{step}-3ep" / "summary.json").read_text())["scenes"]["short"]
    assert row["episodes"] == 3 and row["scene"].endswith("short.toml (the copy saved with the run)")
    assert row["scene_toml"] == SHORT  # what compare_trajectories draws, with no file to find
    # A bad copy is blamed on the copy, not on the scene file of that name (which is fine).
    from jaxuav.training import config as C
    from jaxuav.sim import scene as sc
    from jaxuav.training import program as T

    with pytest.raises(sc.SceneError, match=r"short.toml \(the copy saved with the run\): TOML syntax error"):
        T.make_env(C.from_dict(ckpt.read_meta(run, "best")["config"]), "[corridor")
    # Another choice of scenes writes beside it, and two files of one name both get a row.
    # With --spread-starts 1 every episode starts at rest at a clear point between the start
    # and the goal (SHORT: start y 0 +- 0.3, goal y 7, margin 0.3), and the summary says so.
    assert ev.main([str(run / "checkpoints" / "best" / str(step)), "--episodes", "2", "--no-gif",
                    "--scene", str(scene), "--scene", str(scene), "--spread-starts", "1"]) == 0
    folder = run / "eval" / f"best-{step}-short-short-2ep-spread1"
    s = json.loads((folder / "summary.json").read_text())
    assert set(s["scenes"]) == {"short", "short-2"} and s["meta"]["spread_starts"] == 1.0
    z = np.load(folder / "trajectories.npz")
    start = np.concatenate([z["short.pos"][:, 0], z["short-2.pos"][:, 0]])
    assert np.all(start[:, 1] <= 7.0 - 0.3) and np.all(np.abs(start[:, 0]) <= 2.0 - 0.3)
    assert np.max(start[:, 1]) > 0.3  # beyond the start box: drawn along the corridor
    assert ev._default_out(ev.parse([str(run), "--spread-starts", "0.5"]), "") == run / "eval" / f"best-{step}-spread0.5"
    # Another seed or episode length is another folder too (they overwrote the default one).
    assert ev._default_out(ev.parse([str(run), "--seed", "3", "--max-steps", "50"]), "") == run / "eval" / f"best-{step}-seed3-50steps"
    capsys.readouterr()


@pytest.mark.slow
def test_notebooks_execute(outputs, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    """Both notebooks run from notebooks/, where a path relative to the repository's root
    (tests/data/run_v1, a run directory in the repository) is found as from the root."""
    monkeypatch.setenv("JAXUAV_EVAL_DIRS", f"mlp={outputs / 'agent'},expert={outputs / 'expert'}")
    monkeypatch.setenv("JAXUAV_RUNS", f"mlp={outputs / 'run'},mlp={outputs / 'run'},v1=tests/data/run_v1")
    for name in ("trajectories", "training_curves"):
        nb = nbformat.read(ROOT / "notebooks" / f"{name}.ipynb", as_version=4)
        NotebookClient(nb, timeout=300, kernel_name="python3",
                       resources={"metadata": {"path": str(ROOT / "notebooks")}}).execute()
        outputs_seen = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
        assert any(o.get("output_type") == "display_data" for o in outputs_seen), name
        assert not any(o.get("output_type") == "error" for o in outputs_seen), name


@pytest.mark.slow
def test_eval_errors(tmp_path, outputs, capsys):
    ev = script("eval")
    assert ev.main([str(tmp_path / "missing")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    assert ev.main([]) == 2
    assert "CHECKPOINT is needed" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert ev.main(["--policy", "expert", "--out", str(blocker / "sub")]) == 2
    assert "cannot write" in capsys.readouterr().err
    assert ev.main(["--policy", "expert", "--out", str(blocker)]) == 2
    assert "is a file, not a directory" in capsys.readouterr().err
    # A checkpoint beside --policy expert is refused, not ignored.
    assert ev.main([str(outputs / "run"), "--policy", "expert", "--out", str(tmp_path / "x")]) == 2
    assert "drop" in capsys.readouterr().err and not (tmp_path / "x").exists()
    assert ev.main([str(outputs / "run"), "--spread-starts", "1.5", "--out", str(tmp_path / "s")]) == 2
    assert "--spread-starts 1.5: expected a fraction in [0, 1]" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
    with pytest.raises(SystemExit) as e:  # argparse's refusal of the pair
        ev.main(["--policy", "expert", "--all-scenes", "--scene", "env2"])
    assert e.value.code == 2 and "not allowed with argument" in capsys.readouterr().err
    # A scene that cannot be read leaves no output directory behind.
    assert ev.main(["--policy", "expert", "--scene", "no_such_scene", "--out", str(tmp_path / "y")]) == 2
    assert "no_such_scene.toml: cannot read" in capsys.readouterr().err and not (tmp_path / "y").exists()
    # A scene whose observations the networks cannot read: multimodal-trained vs the sensor run.
    import shutil

    bad = tmp_path / "run"
    shutil.copytree(outputs / "run", bad)
    for p in (bad / "checkpoints").rglob("state"):
        for f in p.rglob("*"):
            if f.is_file() and f.stat().st_size > 64:
                f.write_bytes(b"corrupt!" * 16)
    assert ev.main([str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "corrupt" in err and "Traceback" not in err


@pytest.mark.slow
def test_eval_perturb_sweeps_one_perturbation(outputs, tmp_path, capsys):
    """--perturb flies every level over eval.py's own episodes: level 0, which changes nothing,
    is the plain evaluation's row (the agent folder: the same seed and 3 episodes), and the
    table, its JSON and its plot have one row per level. A bad name or level is one line
    naming the flag, and leaves no folder."""
    ev = script("eval")
    out = tmp_path / "sweep"
    assert ev.main([str(outputs / "run"), "--episodes", "3", "--perturb", "mass=0,0.5", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    rows = json.loads((out / "sweep_mass.json").read_text())["scenes"]["short"]
    assert [r["level"] for r in rows] == [0.0, 0.5] and all(r["episodes"] == 3 for r in rows)
    plain = json.loads((outputs / "agent" / "summary.json").read_text())["scenes"]["short"]
    for k in ("success_rate", "collision_rate", "timeout_rate", "obstacles_passed_mean"):
        assert rows[0][k] == plain[k], k
    for r in rows:  # every episode ends one way
        ways = ("success_rate", "collision_rate", "timeout_rate", "non_finite_rate", "other_termination_rate")
        assert abs(sum(r[k] for k in ways) - 1.0) < 1e-9
    table = (out / "sweep_mass.md").read_text().splitlines()
    assert table[0] == "| scene | mass (relative) | success | collision | timeout | passed |"
    assert [line.split(" | ")[:2] for line in table[2:]] == [["| short", "0"], ["| short", "0.5"]]
    assert table[3] == (f"| short | 0.5 | {rows[1]['success_rate']:.2f} | {rows[1]['collision_rate']:.2f} | "
                        f"{rows[1]['timeout_rate']:.2f} | {rows[1]['obstacles_passed_mean']:.2f} |")
    assert table[3] in printed and (out / "sweep_mass.png").stat().st_size > 1000
    for flag, says in (("weight=0.1", "--perturb 'weight=0.1': unknown perturbation 'weight'; accepted: mass, "),
                       ("mass=0,x", "--perturb 'mass=0,x': level 'x' is not a number"),
                       ("mass=-1", "--perturb mass=-1: mass = [-1.0, -1.0]: expected lo > -1"),
                       ("obs_latency=1.5", "level '1.5': obs_latency counts whole decisions")):
        assert ev.main([str(outputs / "run"), "--perturb", flag, "--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err
        assert says in err and err.count("\n") == 1, err
    assert not (tmp_path / "bad").exists()


V1_RUN = ROOT / "tests" / "data" / "run_v1"  # a GTrXL-SAC run of jaxuav 0.1.0: no policy item


def _random_inputs(inputs, rng):
    """One array per (name, ShapeDtypeStruct) of `export.signature`: normal floats, uniform
    bytes (a depth image), bools of either value (a GTrXL memory's valid slots)."""
    out = []
    for _, s in inputs:
        if s.dtype == bool:
            out.append(rng.random(s.shape) < 0.5)
        elif s.dtype == np.uint8:
            out.append(rng.integers(0, 256, s.shape, dtype=np.uint8))
        else:
            out.append(rng.standard_normal(s.shape).astype(s.dtype))
    return out


@pytest.mark.slow
def test_load_policy_reads_the_policy_item_alone_in_under_a_second(outputs, tmp_path):
    """Every checkpoint holds the actor's parameters as a nested item that plain orbax reads;
    `jaxuav.load_policy` restores them (equal to the training state's) with the policy's
    record, reading nothing else: a corrupt training state does not stop it, a corrupt
    policy item is refused in one line, and so are parameters of another config, at the
    step's first trace."""
    import shutil
    import time

    import orbax.checkpoint as ocp

    import jaxuav
    from jaxuav.evaluation import restore
    from jaxuav.training import checkpoint as ckpt

    run = outputs / "run"
    d, step = ckpt.resolve(run, "best")
    step_dir = d / str(step)
    with ocp.StandardCheckpointer() as reader:
        plain = reader.restore(step_dir / "policy")
    assert set(plain) == {"actor"} and plain["actor"]["params"]["fc_0"]["kernel"].shape == (10, 16)
    t0 = time.perf_counter()
    policy = jaxuav.load_policy(run)
    seconds = time.perf_counter() - t0
    print(f"load_policy: {seconds:.3f} s (MLP-SAC, CPU, in a warm process)")
    assert seconds < 1.0 and policy.source == "policy" and policy.step_dir == step_dir
    state = restore.load(run)  # the actor of the training state, with the run's env
    for a, b in zip(jax.tree.leaves(state.actor), jax.tree.leaves(policy.actor)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(jax.tree.leaves(plain["actor"])[0], np.asarray(jax.tree.leaves(policy.actor)[0]))
    assert policy.observation == {"state": jax.ShapeDtypeStruct((10,), np.float32)} and policy.init == ()
    assert policy.v_max == state.v_max == 2.0 and policy.spec["decision_dt"] == state.env.decision_dt
    offset, scale = state.env.state_scaling()  # SHORT: 4 m wide, goal at y 7, 3 m high
    assert policy.spec["state_scaling"] == {"offset": offset.tolist(), "scale": scale.tolist()}
    assert offset.tolist()[:3] == [0.0, 3.5, 1.5] and scale.tolist()[:6] == [2.0, 3.5, 1.5, 2.0, 2.0, 2.0]
    assert policy.spec["action"] == {"shape": [3], "units": "m/s", "low": -2.0, "high": 2.0}
    bad = tmp_path / "run"
    shutil.copytree(run, bad)
    for f in (bad / "checkpoints").rglob("state/**/*"):
        if f.is_file() and f.stat().st_size > 64:
            f.write_bytes(b"corrupt!" * 16)
    assert jaxuav.load_policy(bad).source == "policy"
    (target,) = [f for f in (bad / "checkpoints" / "best" / str(step) / "policy").rglob("*")
                 if f.is_file() and f.stat().st_size > 64][:1]
    target.write_bytes(b"corrupt!" * 16)
    with pytest.raises(ckpt.CheckpointError, match="checkpoint is corrupt: policy/.* differs from the checksum"):
        jaxuav.load_policy(bad)
    other = tmp_path / "other"  # the config of a wider MLP beside this one's parameters
    shutil.copytree(run / "checkpoints" / "best" / str(step), other / str(step))
    (other / str(step) / ckpt.CHECKSUMS).unlink()
    meta = json.loads((other / str(step) / "meta" / "metadata").read_text())
    meta["config"]["net"]["mlp_hidden"] = 32
    (other / str(step) / "meta" / "metadata").write_text(json.dumps(meta))
    wider = jaxuav.load_policy(other / str(step))
    with pytest.raises(ckpt.CheckpointError, match=r"policy: the policy does not match this config/code: .*"
                                                   r"fc_0.*\(10, 32\).*\(10, 16\)"):
        jax.eval_shape(wider.step, wider.init, wider.observation)


class _Drift:
    """A brax-style env of the corridor's observation and action without its physics (so a
    rollout compiles in a moment): the state decays and the action pushes it, obs['state']
    <- 0.8 obs['state'] + 0.1 [a, a, a, 0], so every action reaches the next observation."""

    observation_size = {"state": (10,)}
    action_size = 3

    def reset(self, rng):
        from brax.envs.base import State

        obs = {"state": jax.random.normal(rng, (10,))}
        zero = jax.numpy.float32(0.0)
        return State(pipeline_state=None, obs=obs, reward=zero, done=zero, metrics={"episode/return": zero})

    def step(self, state, action):
        push = jax.numpy.concatenate([action, action, action, jax.numpy.zeros(1)])
        return state.replace(obs={"state": 0.8 * state.obs["state"] + 0.1 * push})


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["mlp", "gtrxl"])
def test_load_policy_step_flies_as_evals_rollout(outputs, agent):
    """The jitted `step` from `init`, one drone and one decision at a time, gives the actions
    that envs.rollout gives under `load`'s policy, eval.py's (its first flag, vmap over
    episodes and while loop), the GTrXL's memory carried; the 0.1.0 GTrXL run, which holds no
    policy item, loads from its training state."""
    import jaxuav
    from jaxuav.envs.rollout import rollout
    from jaxuav.evaluation import restore

    run = outputs / "run" if agent == "mlp" else V1_RUN
    policy = jaxuav.load_policy(run)
    assert policy.source == ("policy" if agent == "mlp" else "state") and policy.config.net.arch == agent
    steps = 6
    out = rollout(_Drift(), restore.load(run).policy(), jax.random.PRNGKey(3), 2, steps,
                  record=lambda s, a, nxt: {"obs": s.obs, "action": a})
    assert np.all(out["valid"])
    step = jax.jit(policy.step)
    for e in range(2):
        memory = policy.init
        for t in range(steps):
            memory, action = step(memory, {"state": out["records"]["obs"]["state"][e, t]})
            np.testing.assert_allclose(action, out["records"]["action"][e, t], atol=1e-6)
    actions = np.asarray(out["records"]["action"])
    assert np.all(np.abs(actions) <= policy.v_max) and np.ptp(actions[0], axis=0).min() > 1e-4  # not constant
    if agent == "gtrxl":  # the memory took part: its window of 2 filled
        assert memory.valid.tolist() == [True, True] and np.any(np.asarray(memory.tokens) != 0)


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["mlp", "gtrxl"])
def test_export_runs_as_jax_does(outputs, tmp_path, agent, capsys):
    """`python -m jaxuav.export` writes ONNX that onnxruntime runs to JAX's outputs (action and
    next memory) on 100 random inputs within 1e-4, and StableHLO that `jax.export` runs to
    them exactly; each with a sidecar naming its inputs and outputs. Prints the ONNX file's
    size and onnxruntime's time a step on this CPU."""
    import shutil
    import time

    import onnxruntime as ort

    import jaxuav
    from jaxuav import export as X
    from jaxuav.export import cli

    run = tmp_path / "run"
    shutil.copytree(outputs / "run" if agent == "mlp" else V1_RUN, run)
    policy = jaxuav.load_policy(run)
    inputs, outputs_ = X.signature(policy)
    names = [n for n, _ in inputs]
    if agent == "mlp":
        assert names == ["obs.state"] and [n for n, _ in outputs_] == ["action"]
    else:  # 1 layer, d_model 8, window 2
        assert names == ["obs.state", "memory.tokens", "memory.valid"]
        assert [(n, s.shape, s.dtype) for n, s in outputs_] == [
            ("action", (3,), np.float32), ("next_memory.tokens", (1, 2, 8), np.float32),
            ("next_memory.valid", (2,), np.bool_)]
    assert cli.main([str(run), "--format", "onnx"]) == 0
    onnx_file = run / "export" / f"best-{policy.step_dir.name}.onnx"
    assert str(onnx_file) in capsys.readouterr().out
    hlo_file = tmp_path / "policy.stablehlo"
    assert cli.main([str(run / "checkpoints" / "best"), "--format", "stablehlo", "--out", str(hlo_file)]) == 0
    side = json.loads(onnx_file.with_name(onnx_file.name + ".json").read_text())
    assert [r["name"] for r in side["inputs"]] == names and side["action"]["units"] == "m/s"
    assert side["observer"] == 0.0  # trained under the cascade without its disturbance observer
    assert side["initial_memory"] == ({} if agent == "mlp" else {"memory.tokens": 0.0, "memory.valid": False})
    assert json.loads(hlo_file.with_name("policy.stablehlo.json").read_text())["inputs"] == side["inputs"]

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(str(onnx_file), options, providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == names
    exported = jax.export.deserialize(bytearray(hlo_file.read_bytes()))
    want_fn = jax.jit(X.flat_step(policy))
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(100):
        args = _random_inputs(inputs, rng)
        want = [np.asarray(x) for x in want_fn(*args)]
        got = session.run(None, dict(zip(names, args)))
        for w, g, h in zip(want, got, exported.call(*args)):
            assert g.dtype == w.dtype and g.shape == w.shape
            worst = max(worst, float(np.max(np.abs(g.astype(np.float64) - w))))
            np.testing.assert_array_equal(np.asarray(h), w)
    assert worst <= 1e-4
    feed = dict(zip(names, args))
    for _ in range(20):
        session.run(None, feed)
    times = []
    for _ in range(200):
        t0 = time.perf_counter()
        session.run(None, feed)
        times.append(time.perf_counter() - t0)
    latency, size = float(np.median(times)), onnx_file.stat().st_size
    print(f"\n{agent}: ONNX {size / 1024:.1f} KiB, onnxruntime {latency * 1e6:.0f} us a step (median of 200, "
          f"1 thread, this CPU); StableHLO {hlo_file.stat().st_size / 1024:.1f} KiB; max |onnx - jax| {worst:.1e}")
    assert 1024 < size < 10 * 2**20 and 0 < latency < 0.05


@pytest.mark.slow
def test_export_errors_are_one_line(tmp_path, outputs, capsys):
    from jaxuav.export import cli

    assert cli.main([str(tmp_path / "missing"), "--format", "onnx"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "no such checkpoint" in err and err.count("\n") == 1
    assert cli.main([str(outputs / "run"), "--format", "onnx", "--platform", "cuda"]) == 2
    assert "--platform is for --format stablehlo" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli.main([str(outputs / "run"), "--format", "tflite"])
    assert e.value.code == 2 and "invalid choice: 'tflite'" in capsys.readouterr().err


def test_nominal_turns_off_randomisation_and_sensor_models_only():
    """eval.py --nominal: the checkpoint's dynamics ranges, wind and sensor models back to the
    defaults, every other field (here the episode length and starts) as the run had it."""
    from jaxuav.envs import corridor as E
    from jaxuav.evaluation import sweep

    trained = E.EnvConfig(max_steps=150, spread_starts=0.5,
                          dynamics=dataclasses.replace(E.EnvConfig().dynamics, mass=(-0.25, 0.25), wind=(0.0, 2.0), gust=1.0),
                          sensors=dataclasses.replace(E.EnvConfig().sensors, depth_noise=0.05, obs_latency=1))
    flown = sweep.nominal(trained)
    assert flown.dynamics == E.EnvConfig().dynamics and flown.sensors == E.EnvConfig().sensors
    assert flown.dynamics.mass == (0.0, 0.0) and flown.dynamics.gust == 0.0 and flown.sensors.obs_latency == 0
    assert dataclasses.replace(flown, dynamics=trained.dynamics, sensors=trained.sensors) == trained
    # A level of a sweep over the nominal config is then the only perturbation flown.
    level = sweep.parse("mass=0.2").config(flown, 0.2)
    assert level.dynamics == dataclasses.replace(E.EnvConfig().dynamics, mass=(0.2, 0.2))
    assert _out_name(["run", "--nominal"]).endswith("-nominal")
    assert _out_name(["run", "--integrator", "Euler", "--nominal"]).endswith("-Euler-nominal")
    assert _out_name(["run", "--observer", "0.3", "--nominal"]).endswith("-observer0.3-nominal")


def test_a_bad_observer_is_refused_by_its_flag(capsys):
    assert script("eval").main(["--policy", "expert", "--observer", "-1"]) == 2
    assert "--observer -1: observer = -1.0: expected a time constant >= 0 s" in capsys.readouterr().err


def _out_name(argv):
    ev = script("eval")
    return ev._default_out(ev.parse(argv), "", pathlib.Path("run/checkpoints/best/100")).name
