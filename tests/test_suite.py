"""Suites of corridors: the held-out suite and the training families load, compile and each
hold every obstacle kind; no training path can name a held-out corridor; the suite table's
rows and mean; `eval.py --suite`'s refusals. The table eval.py writes from flown corridors
is checked in tests/test_eval.py, on its expert run."""

import dataclasses
import json
import pathlib
import re

import numpy as np
import pytest

from jaxuav.evaluation import report
from jaxuav.sim import scene as sc
from jaxuav.training import config as C

from repo_scripts import script

ROOT = pathlib.Path(__file__).resolve().parent.parent
HELDOUT = sorted((ROOT / "scenes" / "heldout").glob("*.toml"))
FAMILIES = sorted((ROOT / "scenes" / "families").glob("*.toml"))
TRAINING = sorted((ROOT / "scenes").glob("*.toml")) + FAMILIES
PAPER = [sc.load(ROOT / "scenes" / f"env{i}.toml").corridor for i in (1, 2, 3)]


def test_heldout_and_families_compile_and_each_set_holds_every_kind(capsys):
    """Every held-out corridor and every family loads and compiles (a family with its checks
    of drawn layouts: start clearance and a path); the held-out set and the family set each
    hold all ten kinds; each held-out corridor is fixed and mixes at least three kinds; and
    the set goes beyond env1-env3's corridors in length, narrowness and height."""
    assert len(HELDOUT) >= 8 and len(FAMILIES) >= 3
    kinds = {}
    for path in HELDOUT + FAMILIES:
        world = sc.load_world(path)
        assert world.num_obstacles == len(re.findall(r"^\[\[obstacle\]\]", path.read_text(), re.M))
        # What `python -m jaxuav.sim.scene` prints: one line per obstacle, each by its kind.
        lines = sc.summary(world).splitlines()[4:]
        assert [ln.split()[1] for ln in lines] == [o.kind for o in world.scene.obstacles]
        kinds[path] = {o.kind for o in world.scene.obstacles}
        fixed = path in HELDOUT
        assert world.scene.is_family != fixed, path.name
        if fixed:
            assert len(kinds[path]) >= 3, path.name
    every = set(sc.OBSTACLE_FIELDS)
    assert set().union(*(kinds[p] for p in HELDOUT)) == every
    assert set().union(*(kinds[p] for p in FAMILIES)) == every
    held = [sc.load(p).corridor for p in HELDOUT]
    assert max(c.goal_y for c in held) > max(c.goal_y for c in PAPER)
    assert min(c.width for c in held) < min(c.width for c in PAPER)
    assert max(c.height for c in held) > max(c.height for c in PAPER)
    assert sc.main([str(HELDOUT[0])]) == 0 and f"scene '{HELDOUT[0].stem}'" in capsys.readouterr().out


def test_no_training_path_names_a_heldout_corridor():
    """Training reads the scene its config names (every preset's, the default's) or a file
    given by path, which `scene.check_trainable` refuses from the suite (tested below): a
    held-out corridor's bare name finds nothing (bare names are looked up in scenes/ only),
    `--all-scenes` leaves the suite out, no training source or family file names the suite,
    and no training scene is a copy of a held-out corridor."""
    assert {"families", "heldout"} <= set(sc.suites())
    for name in C.PRESETS:
        scene = sc.scene_path(C.preset(name).scene).resolve()
        assert scene.parent == sc.SCENES_DIR and scene.exists(), name
    for path in HELDOUT:
        found = sc.scene_path(path.stem)
        assert found == sc.SCENES_DIR / path.name and not found.exists()
    assert not set(sc.SCENES_DIR.glob("*.toml")) & set(HELDOUT)  # what --all-scenes flies
    sources = [ROOT / "train.py", *TRAINING] + [p for layer in ("training", "encoder", "envs", "agents")
                                                 for p in (ROOT / "jaxuav" / layer).rglob("*.py")]
    assert [p for p in sources if "heldout" in p.read_text()] == []

    def shape(path):  # a corridor as flown: section, start, goal and obstacles, not its name
        s = sc.load(path)
        return json.dumps([dataclasses.asdict(s.corridor), [
            (o.kind, {k: np.asarray(v).tolist() for k, v in o.lo.items()}, {k: np.asarray(v).tolist() for k, v in o.hi.items()})
            for o in s.obstacles]], sort_keys=True)

    assert not {shape(p) for p in HELDOUT} & {shape(p) for p in TRAINING}
    names = {sc.load(p).name for p in TRAINING}
    assert not {sc.load(p).name for p in HELDOUT} & names


def test_suite_table_rows_and_mean():
    """Hand-made summaries of two corridors: each row's rates, obstacles passed of the total
    and its share; the mean row averages them, its time to goal over the corridor that has
    one, which the markdown says."""
    def row(success, collision, timeout, passed, total, ttg):
        return {"episodes": 4, "success_rate": success, "collision_rate": collision, "timeout_rate": timeout,
                "non_finite_rate": 0.0, "other_termination_rate": 1 - success - collision - timeout,
                "obstacles_passed_mean": passed, "obstacles": total, "time_to_goal_mean_s": ttg}

    t = report.suite_table({"a": row(1.0, 0.0, 0.0, 3.0, 3, 10.0), "b": row(0.0, 0.5, 0.25, 1.0, 4, None)})
    a, b = t["corridors"]
    assert (a["corridor"], a["obstacles_passed_share"], b["obstacles_passed_share"]) == ("a", 1.0, 0.25)
    assert b["other_rate"] == pytest.approx(0.25)
    m = t["mean"]
    assert (m["success_rate"], m["collision_rate"], m["timeout_rate"]) == (0.5, 0.25, 0.125)
    assert m["other_rate"] == pytest.approx(0.125)
    assert (m["obstacles_passed_mean"], m["obstacles"], m["obstacles_passed_share"]) == (2.0, 3.5, 0.625)
    assert (m["time_to_goal_mean_s"], m["time_to_goal_corridors"]) == (10.0, 1)
    md = report.suite_markdown(t, "Suite x").splitlines()
    assert md[0] == "# Suite x"
    assert md[4] == "| a | 1.00 | 0.00 | 0.00 | 0.00 | 3.00 of 3 | 100% | 10.0 |"
    assert md[5] == "| b | 0.00 | 0.50 | 0.25 | 0.25 | 1.00 of 4 | 25% | - |"
    assert md[6] == "| **mean** | 0.50 | 0.25 | 0.12 | 0.12 | 2.00 of 3.50 | 62% | 10.0 (1 of 2 corridors) |"


def test_eval_refuses_a_suite_that_does_not_exist(tmp_path, capsys):
    """In one line naming the suites there are, before any output folder exists; and --suite
    goes with no --scene. The suite's folder name names the default output folder."""
    ev = script("eval")
    assert ev.main(["--policy", "expert", "--suite", "no_such_suite", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such suite" in err and "families" in err and "heldout" in err
    assert not (tmp_path / "x").exists()
    (tmp_path / "empty").mkdir()
    assert ev.main(["--policy", "expert", "--suite", str(tmp_path / "empty"), "--out", str(tmp_path / "x")]) == 2
    assert "holds no .toml scene files" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ev.main(["--policy", "expert", "--suite", "heldout", "--scene", "env1"])
    assert "not allowed with argument" in capsys.readouterr().err
    args = ev.parse(["--policy", "expert", "--suite", "heldout", "--episodes", "64"])
    scenes, named = ev._scenes_asked(args, [])
    assert scenes == [str(p) for p in HELDOUT]
    assert ev._default_out(args, named) == pathlib.Path("eval/expert-suite-heldout-64ep")


def test_training_refuses_a_corridor_for_evaluation_only(tmp_path, capsys):
    """train.py and the encoder's trainer refuse a held-out corridor as their scene in one
    line, before anything is written; the training scenes and families pass."""
    from jaxuav.encoder import cli as encoder_cli
    from jaxuav.training import program as T

    slalom = ROOT / "scenes" / "heldout" / "slalom.toml"
    with pytest.raises(sc.SceneError, match="a suite for evaluation only"):
        T.load_scene(C.preset("cpu", scene=str(slalom)))
    for path in TRAINING:
        sc.check_trainable(path)
    train = script("train")
    assert train.main(["--scene", str(slalom), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "scenes/heldout/, a suite for evaluation only" in err
    assert encoder_cli.main(["train", "--scene", str(slalom), "--out", str(tmp_path / "enc")]) == 2
    assert "--scene = " in capsys.readouterr().err
    assert not (tmp_path / "run").exists() and not (tmp_path / "enc").exists()


def test_eval_scenes_resolve_files_names_and_suites_and_refuse_by_name():
    """eval_scenes entries: a suite name expands to its files in order, named by their stems;
    a bare name where a list goes is a list of one; best_on names what it ranks by and
    refuses a suite for evaluation only; two scenes of one name are refused."""
    from jaxuav.training import program as T

    cfg = C.override(C.preset("cpu"), ["eval_scenes=heldout"])
    assert cfg.eval_scenes == ("heldout",)
    scenes = T.load_eval_scenes(cfg)
    assert list(scenes) == [p.stem for p in HELDOUT]
    assert [text for _, text in scenes.values()] == [p.read_text() for p in HELDOUT]
    mixed = T.load_eval_scenes(C.preset("cpu", eval_scenes=("env2", "scenes/families", "scenes/env3.toml")))
    assert list(mixed) == ["env2", *(p.stem for p in FAMILIES), "env3"]
    with pytest.raises(sc.SceneError, match="choosing checkpoints on it tunes on it"):
        T.load_eval_scenes(C.preset("cpu", eval_scenes=("families", "heldout"), best_on="eval_scenes"))
    assert len(T.load_eval_scenes(C.preset("cpu", eval_scenes=("families",), best_on="eval_scenes"))) == len(FAMILIES)
    with pytest.raises(sc.SceneError, match="two scenes named 'env1'"):
        T.load_eval_scenes(C.preset("cpu", eval_scenes=("env1", "scenes/env1.toml")))
    with pytest.raises(sc.SceneError, match="no such suite"):
        T.load_eval_scenes(C.preset("cpu", eval_scenes=("no_such_thing",)))
    with pytest.raises(C.ConfigError, match="best_on = 'eval_scenes' with no eval_scenes"):
        C.preset("cpu", best_on="eval_scenes")
    with pytest.raises(C.ConfigError, match="best_on = 'heldout': expected 'scene' or 'eval_scenes'"):
        C.preset("cpu", best_on="heldout")


def test_best_checkpoint_on_eval_scenes_ranks_their_mean():
    """best_on = 'eval_scenes' ranks by their mean success, then their share of obstacles
    passed; the default ranks by the training scene's evaluation."""
    from jaxuav.training import checkpoint as ckpt

    e = {"eval/success_rate": 1.0, "eval/obstacles_passed": 4.0, "eval_scenes/success_rate": 0.25,
         "eval_scenes/obstacles_passed_share": 0.5}
    assert ckpt.eval_score(e) == (1.0, 4.0)
    assert ckpt.eval_score(e, "eval_scenes") == (0.25, 0.5)
