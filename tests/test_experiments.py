"""The experiment runner: a spec's grid and its refusals, the train.py command of each run,
resuming where a stopped experiment left off, and the results table's figures by hand.

train.py itself is replaced by a stand-in that writes what a run leaves (metrics rows and a
checkpoint), so these tests compile nothing; the runs it launches are train.py's own tests'."""

import dataclasses
import json
import pathlib
import shutil

import pytest

from jaxuav.experiments import cli, table
from jaxuav.experiments import run as R
from jaxuav.experiments import spec as S

from repo_scripts import script

GRID = {"name": "grid", "algorithms": ["gtrxl_sac", "ppo"], "scenes": ["env1"], "obs": ["sensor"], "seeds": [0, 1],
        "minutes": 2, "set": ["eval_every=5"]}


def test_grid_cells_and_their_train_commands():
    spec = S.parse(GRID, "grid.toml")
    assert [c.name for c in spec.cells()] == ["gtrxl_sac-env1-sensor-s0", "gtrxl_sac-env1-sensor-s1",
                                             "ppo-env1-sensor-s0", "ppo-env1-sensor-s1"]
    cell = spec.cells()[2]
    assert spec.train_args(cell, pathlib.Path("out/x")) == [
        "--scene", "env1", "--obs", "sensor", "--agent", "mlp", "--seed", "0", "--minutes", "2",
        "--set", "algo=ppo", "--set", "eval_every=5", "--out", "out/x", "--no-progress"]
    assert R.command(spec, cell, pathlib.Path("runs/grid")) == (
        "python train.py --scene env1 --obs sensor --agent mlp --seed 0 --minutes 2 --set algo=ppo "
        "--set eval_every=5 --out runs/grid/ppo-env1-sensor-s0 --no-progress")
    # The config each run gets is train.py's: the CPU's PPO preset for ppo, GTrXL-SAC's for gtrxl_sac.
    assert spec.config(cell, "cpu").algo == "ppo" and spec.config(cell, "cpu").num_drones == 64
    assert spec.config(spec.cells()[0], "cpu").net.arch == "gtrxl" and spec.config(cell, "cpu").eval_every == 5
    own = S.parse({**GRID, "preset": "cpu_gtrxl", "algorithm": {"ppo": {"preset": "cpu_ppo", "set": ["ppo.epochs=2"]}}})
    assert own.train_args(own.cells()[2], pathlib.Path("o"))[8:18] == [
        "--preset", "cpu_ppo", "--minutes", "2", "--set", "algo=ppo", "--set", "eval_every=5", "--set", "ppo.epochs=2"]
    assert own.config(own.cells()[2], "cpu").ppo.epochs == 2 and own.train_args(own.cells()[0], pathlib.Path("o"))[9] == "cpu_gtrxl"


def test_each_runs_config_is_the_one_train_py_builds(capsys):
    """`Spec.config` (what the runner checks before any run starts) against the config that
    `train.py --print-config` builds from the same cell's arguments: equal field for field,
    preset choice, scene name and overrides included."""
    import jax

    from jaxuav.training import config as C

    train = script("train")
    grids = [S.parse(GRID, "grid.toml"),
             S.parse({**GRID, "algorithms": ["sac", "gtrxl_ppo"], "obs": ["multimodal"], "steps": 8192,
                      "algorithm": {"gtrxl_ppo": {"preset": "cpu_ppo", "set": ["ppo.epochs=2"]}}}, "own.toml")]
    for spec in grids:
        for cell in spec.cells()[::2]:
            assert train.main([*spec.train_args(cell, pathlib.Path("unused")), "--print-config"]) == 0
            built = C.from_dict(json.loads(capsys.readouterr().out))
            assert built == spec.config(cell, jax.default_backend()), cell.name


@pytest.mark.parametrize("path", sorted((pathlib.Path(__file__).parents[1] / "experiments").glob("*.toml")),
                         ids=lambda p: p.stem)
@pytest.mark.parametrize("backend", ["cpu", "gpu"])
def test_every_shipped_spec_builds_each_runs_config(path, backend):
    """The specs of experiments/ as their runs would start them: every cell's config builds
    (each field known and in range) on either backend's presets, and its eval_scenes load
    (each entry found, no two corridors of one name)."""
    from jaxuav.training.program import load_eval_scenes

    spec = S.load(path, backend)
    loaded = set()  # each list of eval_scenes once: cells share them, and each load compiles its corridors
    for cell in spec.cells():
        cfg = spec.config(cell, backend)
        assert cfg.seed == cell.seed, cell.name
        if cfg.eval_scenes not in loaded:
            assert len(load_eval_scenes(cfg)) >= len(cfg.eval_scenes), cell.name
            loaded.add(cfg.eval_scenes)


def test_variants_run_every_cell_once_each_with_their_settings_last(tmp_path):
    spec = S.parse({**GRID, "algorithms": ["sac"], "seeds": [0], "set": ["sac.n_step=3"],
                    "variant": {"base": {"set": []}, "long": {"set": ["sac.n_step=10", "demos=8"]}}}, "grid.toml")
    assert [c.name for c in spec.cells()] == ["sac-base-env1-sensor-s0", "sac-long-env1-sensor-s0"]
    base, long = spec.cells()
    assert spec.train_args(long, pathlib.Path("o"))[10:] == [
        "--set", "algo=sac", "--set", "sac.n_step=3", "--set", "sac.n_step=10", "--set", "demos=8",
        "--out", "o", "--no-progress"]
    assert spec.config(base, "cpu").sac.n_step == 3 and spec.config(base, "cpu").demos == 16  # the cpu preset's
    assert spec.config(long, "cpu").sac.n_step == 10 and spec.config(long, "cpu").demos == 8
    assert long.label == "SAC [long]" and long.group == ("sac", "long", "env1", "sensor")
    # The ablation the repository ships parses, each variant's config one change from the base.
    ablation = S.load(pathlib.Path(__file__).parents[1] / "experiments" / "paper_ablation.toml")
    configs = {c.variant: ablation.config(c, "cpu") for c in ablation.cells() if c.seed == 0}
    assert configs["paper"].env.normalize_state is False and configs["paper"].sac.max_grad_norm == 0
    assert configs["paper"].sac.reward_scale == 1 and configs["paper"].sac.n_step == 1
    paper = configs["paper"]
    assert configs["reward_scale"] == dataclasses.replace(paper, sac=dataclasses.replace(paper.sac, reward_scale=10.0))
    assert configs["normalised_state"].env.normalize_state is True and len(configs) == 9
    # A table row per variant, named after it.
    _rows(tmp_path / "sac-base-env1-sensor-s0", [(200, 20.0, 5, 0.25)])
    _rows(tmp_path / "sac-long-env1-sensor-s0", [(200, 20.0, 5, 1.0)])
    rows = table.summarize(spec, tmp_path)["rows"]
    assert [(r["variant"], r["label"], r["final_success_mean"]) for r in rows] == [
        ("base", "SAC [base]", 0.25), ("long", "SAC [long]", 1.0)]
    assert table.markdown(table.summarize(spec, tmp_path)).splitlines()[3].startswith("| 2 | SAC [long] | env1 | sensor | 1.00 |")


@pytest.mark.parametrize("change, says", [
    ({"algorithms": ["sac", "dqn"]}, "grid.toml: algorithms = 'dqn': expected one of gtrxl_sac, sac, gtrxl_ppo, ppo"),
    ({"scenes": ["no_such_corridor"]}, "grid.toml: scenes = 'no_such_corridor': no such scene file"),
    ({"obs": ["lidar"]}, "grid.toml: obs = 'lidar': expected one of sensor, multimodal"),
    ({"seeds": [0, 0]}, "grid.toml: seeds = [0, 0]: lists a value twice"),
    ({"seeds": [0, "1"]}, "grid.toml: seeds = '1': expected a int"),
    ({"minutes": 0}, "grid.toml: minutes = 0: expected a number of minutes > 0"),
    ({"test_episodes": 0}, "grid.toml: test_episodes = 0: expected a whole number of episodes >= 1"),
    ({"preset": "fast"}, "grid.toml: preset = 'fast': expected one of cpu, "),
    ({"set": ["sac.gamma"]}, "grid.toml: set = ['sac.gamma']: expected a list of 'PATH=VALUE' strings"),
    ({"seed": [0]}, "grid.toml: seed = [0]: unknown field; known: name, "),
    ({"algorithm": {"sac": {"preset": "cpu"}}}, "grid.toml: algorithm.sac = {'preset': 'cpu'}: is not one of this spec's"),
    ({"scenes": ["env1", "scenes/env1.toml"]}, "grid.toml: scenes = 'scenes/env1.toml': names the run directories as 'env1'"),
    ({"set": ["seed=3"]}, "grid.toml: set = 'seed=3': seed is the grid's own: set it with the spec's seeds"),
    ({"algorithm": {"ppo": {"set": ["net.arch=gtrxl"]}}}, "grid.toml: algorithm.ppo.set = 'net.arch=gtrxl': net.arch is the grid's own"),
    # The whole config of every run is built: a field a run would refuse is refused before any runs.
    ({"set": ["sac.gamma=1.5"]}, "grid.toml: run gtrxl_sac-env1-sensor-s0: sac.gamma = 1.5: expected in [0, 1)"),
    ({"set": ["sac.gama=0.9"]}, "grid.toml: run gtrxl_sac-env1-sensor-s0: unknown field 'sac.gama'"),
    ({"steps": 500}, "grid.toml: run gtrxl_sac-env1-sensor-s0: iters_per_chunk = 50: one chunk is 800 env steps"),
    ({"variant": {"Big-One": {"set": []}}}, "grid.toml: variant.Big-One = {'set': []}: a variant's name names its run"),
    ({"variant": {"x": {"set": ["demos=8"], "preset": "gpu"}}}, "grid.toml: variant.x = {'set': ['demos=8'], 'preset': "
                                                                 "'gpu'}: expected a table of 'set' only"),
    ({"variant": {"x": {"set": ["scene=env2"]}}}, "grid.toml: variant.x.set = 'scene=env2': scene is the grid's own"),
    ({"variant": {"x": {"set": ["demos=-1"]}}}, "grid.toml: run gtrxl_sac-x-env1-sensor-s0: demos = -1"),
])
def test_a_bad_spec_is_one_line_naming_file_field_and_value(change, says):
    with pytest.raises(S.ExperimentError) as e:
        S.parse({**GRID, **change}, "grid.toml")
    assert str(e.value).startswith(says), str(e.value)
    assert "\n" not in str(e.value)


class FakeTrain:
    """train.py's stand-in: each launch appends a chunk row (100 env steps, `wall` seconds
    more) and a checkpoint there, and exits with `rc[cell name]` (0 when not named)."""

    def __init__(self, wall: float = 30.0, rc: dict | None = None, success: float = 1.0, lost: dict | None = None):
        self.calls, self.wall, self.rc, self.success = [], wall, dict(rc or {}), success
        self.lost = dict(lost or {})  # {cell name: seconds of a chunk lost after the checkpoint}

    def __call__(self, args, log, env, script=R.TRAIN):
        if script == R.EVAL:  # test flights: eval.py's summary of one scene
            run_dir = pathlib.Path(args[0])
            self.calls.append((run_dir.name + " test", args))
            rc = self.rc.get(run_dir.name + " test", 0)
            if rc == 0:
                (run_dir / "test").mkdir(exist_ok=True)
                scene = {"success_rate": 0.75, "mean_speed_mps": 1.5, "mean_jerk_mps3": 12.25, "roll_std_deg": 3.0,
                         "pitch_std_deg": 4.5, "episodes": 8}
                (run_dir / "test" / "summary.json").write_text(json.dumps({"scenes": {"env1": scene}}))
            return rc
        run_dir = pathlib.Path(args[args.index("--out") + 1])
        self.calls.append((run_dir.name, args))
        self.env = env
        if "--seeds" in args:  # a row's seeds in one program: each into run_dir/s<seed>, one exit status
            at = args.index("--seeds") + 1
            seeds = args[at:next((i for i in range(at, len(args)) if args[i].startswith("--")), len(args))]
            for seed in seeds:
                (run_dir / f"s{seed}").mkdir(parents=True, exist_ok=True)
                self.chunk(run_dir / f"s{seed}", run_dir.name)
            return self.rc.get(run_dir.name, 0)
        self.chunk(run_dir, run_dir.name)
        return self.rc.get(run_dir.name, 0)

    def chunk(self, run_dir: pathlib.Path, name: str) -> None:
        rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()] \
            if (run_dir / "metrics.jsonl").exists() else []
        n = len(rows)
        row = {"chunk": n, "env_steps": 100 * (n + 1), "wall_s": self.wall * (n + 1), "chunk/episodes": 4.0,
               "eval/success_rate": self.success, "eval/obstacles_passed": 4.0 * self.success}
        with open(run_dir / "metrics.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        step = run_dir / "checkpoints" / "last" / str(row["env_steps"])
        for part in ("meta", "state"):
            (step / part).mkdir(parents=True, exist_ok=True)
        (step / "meta" / "metadata").write_text(json.dumps({"env_steps": row["env_steps"], "chunk": n}))
        if self.lost.get(name):  # a chunk past the checkpoint, whose row a crash left
            with open(run_dir / "metrics.jsonl", "a") as f:
                f.write(json.dumps({**row, "chunk": n + 1, "env_steps": row["env_steps"] + 100,
                                    "wall_s": row["wall_s"] + self.lost[name]}) + "\n")


def test_a_stopped_experiment_goes_on_where_it_stopped(tmp_path):
    spec = S.parse(GRID, "grid.toml")
    # A run that started but never checkpointed: nothing to keep, it starts again.
    (tmp_path / "ppo-env1-sensor-s1").mkdir(parents=True)
    (tmp_path / "ppo-env1-sensor-s1" / "train.log").write_text("killed while compiling\n")
    # gtrxl_sac s1 fails, 45 s after its checkpoint; ppo s0 is interrupted.
    train = FakeTrain(rc={"gtrxl_sac-env1-sensor-s1": 2, "ppo-env1-sensor-s0": R.INTERRUPTED},
                      lost={"gtrxl_sac-env1-sensor-s1": 45.0})
    statuses = R.run(spec, tmp_path, launch=train, say=lambda s: None)
    # Interrupted: the runs after it are not started.
    assert statuses == {"gtrxl_sac-env1-sensor-s0": "done", "gtrxl_sac-env1-sensor-s1": "failed",
                        "ppo-env1-sensor-s0": "interrupted"}
    assert [c for c, _ in train.calls] == list(statuses)
    assert train.calls[0][1] == spec.train_args(spec.cells()[0], tmp_path / "gtrxl_sac-env1-sensor-s0")
    failed = R.read_status(tmp_path / "gtrxl_sac-env1-sensor-s1")
    assert failed["status"] == "failed" and failed["exit_status"] == 2 and failed["attempts"] == 1
    assert failed["command"] == R.command(spec, spec.cells()[1], tmp_path)

    train = FakeTrain()
    statuses = R.run(spec, tmp_path, launch=train, say=lambda s: None)
    assert set(statuses.values()) == {"done"}
    # The done run is left alone; the failed and the interrupted ones resume from their
    # checkpoints with what is left of their 2 minutes (30 s of wall-clock used by the
    # checkpoint, whatever a lost chunk after it took); the run with no checkpoint starts
    # from scratch, its earlier log kept beside the new one.
    assert train.calls == [
        ("gtrxl_sac-env1-sensor-s1", ["--out", str(tmp_path / "gtrxl_sac-env1-sensor-s1"), "--resume", "--no-progress",
                                      "--minutes", "1.5"]),
        ("ppo-env1-sensor-s0", ["--out", str(tmp_path / "ppo-env1-sensor-s0"), "--resume", "--no-progress",
                                "--minutes", "1.5"]),
        ("ppo-env1-sensor-s1", spec.train_args(spec.cells()[3], tmp_path / "ppo-env1-sensor-s1"))]
    assert (tmp_path / "ppo-env1-sensor-s1" / "train.log.1").read_text() == "killed while compiling\n"
    assert R.read_status(tmp_path / "gtrxl_sac-env1-sensor-s1")["attempts"] == 2
    # A run whose minutes are used is done without another launch.
    d = tmp_path / "gtrxl_sac-env1-sensor-s0"
    (d / R.STATUS).unlink()
    with open(d / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"chunk": 1, "env_steps": 200, "wall_s": 120.0}) + "\n")
    (d / "checkpoints" / "last" / "200" / "state").mkdir(parents=True)  # the time limit's checkpoint
    (d / "checkpoints" / "last" / "200" / "meta").mkdir()
    (d / "checkpoints" / "last" / "200" / "meta" / "metadata").write_text(json.dumps({"env_steps": 200, "chunk": 1}))
    train = FakeTrain()
    assert R.run(spec, tmp_path, launch=train, say=lambda s: None)["gtrxl_sac-env1-sensor-s0"] == "done"
    assert train.calls == []


def test_seeds_in_one_program_train_each_row_in_one_command_and_resume_it_together(tmp_path, capsys):
    spec = S.parse({**GRID, "seeds_in_one_program": True}, "grid.toml")
    row = spec.rows()[1]
    home = tmp_path / "ppo-env1-sensor"
    assert [c.name for c in row] == ["ppo-env1-sensor-s0", "ppo-env1-sensor-s1"]
    assert spec.run_dir(row[1], tmp_path) == home / "s1"
    assert spec.row_args(row, home) == [
        "--scene", "env1", "--obs", "sensor", "--agent", "mlp", "--seeds", "0", "1", "--minutes", "2",
        "--set", "algo=ppo", "--set", "eval_every=5", "--out", str(home), "--no-progress"]
    # train.py takes the row's arguments: a config for each seed.
    assert script("train").main([*spec.row_args(row, home), "--print-config"]) == 0
    text, configs, at = capsys.readouterr().out, [], 0
    while text[at:].strip():
        config, at = json.JSONDecoder().raw_decode(text, len(text) - len(text[at:].lstrip()))
        configs.append(config)
    assert [(c["seed"], c["algo"], c["net"]["arch"]) for c in configs] == [(0, "ppo", "mlp"), (1, "ppo", "mlp")]
    train = FakeTrain(rc={"ppo-env1-sensor": 2}, lost={"ppo-env1-sensor": 45.0})
    statuses = R.run(spec, tmp_path, launch=train, say=lambda s: None)
    assert statuses == {"gtrxl_sac-env1-sensor-s0": "done", "gtrxl_sac-env1-sensor-s1": "done",
                        "ppo-env1-sensor-s0": "failed", "ppo-env1-sensor-s1": "failed"}
    # One launch a row, its log the row's; each seed's run and cell.json in its own folder.
    assert [c for c, _ in train.calls] == ["gtrxl_sac-env1-sensor", "ppo-env1-sensor"]
    assert train.calls[1][1] == spec.row_args(row, home)
    for seed in (0, 1):
        record = R.read_status(home / f"s{seed}")
        assert record["status"] == "failed" and record["seeds_in_one_program"] == [0, 1]
        assert record["command"] == "python train.py " + " ".join(spec.row_args(row, home))
    # Again: the failed row resumes its seeds together, with what is left of their minutes
    # by the clock at their checkpoint (30 s); the done row is left alone.
    train = FakeTrain()
    assert set(R.run(spec, tmp_path, launch=train, say=lambda s: None).values()) == {"done"}
    assert train.calls == [("ppo-env1-sensor", ["--seeds", "0", "1", "--out", str(home), "--resume", "--no-progress",
                                                "--minutes", "1.5"])]
    summary = table.summarize(spec, tmp_path)
    assert [r["command"] for r in summary["rows"]] == [R.command(spec, r[0], tmp_path) for r in spec.rows()]
    assert summary["rows"][1]["seeds"][1]["env_steps"] == 300  # read from the seed's own folder
    # Seeds whose checkpoints part (one resumed alone since) cannot resume as one program:
    # the row fails naming them, and nothing is launched or deleted.
    shutil.rmtree(home / "s1" / "checkpoints" / "last" / "300")
    for seed in (0, 1):
        (home / f"s{seed}" / R.STATUS).unlink()
    said, train = [], FakeTrain()
    assert R.run(spec, tmp_path, launch=train, say=said.append)["ppo-env1-sensor-s1"] == "failed"
    assert train.calls == [] and (home / "s0" / "checkpoints" / "last" / "300").is_dir()
    assert any("its seeds' last checkpoints differ (s0: 300 env steps, s1: 100 env steps)" in x for x in said)
    shutil.rmtree(home / "s1" / "checkpoints")
    said = []
    assert R.run(spec, tmp_path, launch=FakeTrain(), say=said.append)["ppo-env1-sensor-s0"] == "failed"
    assert any("(s0: 300 env steps, s1: none)" in x and f"delete {home} to train the row again" in x for x in said)
    # A row stopped before its first checkpoint starts again: its seeds' folders cleared, the
    # row's log kept beside the new one; then each seed flies its own test flights.
    shutil.rmtree(home)
    (home / "s0").mkdir(parents=True)
    (home / "s0" / "metrics.jsonl").write_text("")
    (home / "train.log").write_text("killed while compiling\n")
    tested = S.parse({**GRID, "seeds_in_one_program": True, "test_episodes": 8}, "grid.toml")
    train = FakeTrain()
    assert set(R.run(tested, tmp_path, launch=train, say=lambda s: None).values()) == {"done"}
    assert [c for c, _ in train.calls] == ["s0 test", "s1 test", "ppo-env1-sensor", "s0 test", "s1 test"]
    assert train.calls[2][1] == tested.row_args(row, home)
    assert (home / "train.log.1").read_text() == "killed while compiling\n" and not (home / "train.log").exists()
    assert [r["env_steps"] for r in table.summarize(tested, tmp_path)["rows"][1]["seeds"].values()] == [100, 100]
    assert all(R.read_status(home / f"s{k}")["test"] == "done" for k in (0, 1))
    # --dry-run: a line a row, its seeds' statuses in seed order.
    status = R.read_status(home / "s1")
    (home / "s1" / R.STATUS).write_text(json.dumps({**status, "status": "failed"}))
    spec_file = tmp_path / "grid.toml"
    spec_file.write_text('name = "grid"\nalgorithms = ["gtrxl_sac", "ppo"]\nscenes = ["env1"]\nobs = ["sensor"]\n'
                         'seeds = [0, 1]\nminutes = 2\nset = ["eval_every=5"]\nseeds_in_one_program = true\n')
    assert cli.main([str(spec_file), "--out", str(tmp_path), "--dry-run"]) == 0
    assert [line.split("  python")[0].strip() for line in capsys.readouterr().out.splitlines()] == [
        "done / done", "done / failed"]
    # The other layout in the same folder is refused before anything runs.
    with pytest.raises(ValueError, match=r"gtrxl_sac-env1-sensor/s0: a run of this grid trained with "
                                         r"seeds_in_one_program = true"):
        R.run(S.parse(GRID, "grid.toml"), tmp_path, launch=FakeTrain(), say=lambda s: None)
    # A spec's field is a boolean.
    with pytest.raises(S.ExperimentError, match=r"grid.toml: seeds_in_one_program = 'yes': expected true or false"):
        S.parse({**GRID, "seeds_in_one_program": "yes"}, "grid.toml")


def test_runs_at_once_share_the_device_and_keep_the_order_of_their_results(tmp_path, monkeypatch):
    """at_once = 3: never more than 3 train.py at a time, each told to take 0.3 of the
    device's memory; the same statuses as one after another, and after an interrupted run
    no new one starts."""
    import threading
    import time

    monkeypatch.delenv("XLA_PYTHON_CLIENT_MEM_FRACTION", raising=False)
    spec = S.parse({**GRID, "seeds": [0, 1, 2, 3]}, "grid.toml")
    lock, active, most = threading.Lock(), [0], [0]

    class Slow(FakeTrain):
        def __call__(self, args, log, env):
            with lock:
                active[0] += 1
                most[0] = max(most[0], active[0])
            time.sleep(0.05)
            try:
                return super().__call__(args, log, env)
            finally:
                with lock:
                    active[0] -= 1

    train = Slow()
    statuses = R.run(spec, tmp_path, launch=train, say=lambda s: None, at_once=3)
    assert list(statuses) == [c.name for c in spec.cells()] and set(statuses.values()) == {"done"}
    assert most[0] == 3 and train.env == {"XLA_PYTHON_CLIENT_MEM_FRACTION": "0.300"}
    assert R.read_status(tmp_path / spec.cells()[0].name)["runs_at_once"] == 3
    # One at a time, the first run stopped by Ctrl-C before train.py handled it: nothing
    # after it starts.
    train = FakeTrain(rc={spec.cells()[0].name: -2})
    statuses = R.run(spec, tmp_path / "again", launch=train, say=lambda s: None)
    assert statuses == {spec.cells()[0].name: "interrupted"} and len(train.calls) == 1 and train.env == {}


def test_test_flights_after_training_and_again_after_they_fail(tmp_path, capsys):
    spec = S.parse({**GRID, "algorithms": ["sac"], "test_episodes": 8}, "grid.toml")
    d0, d1 = tmp_path / "sac-env1-sensor-s0", tmp_path / "sac-env1-sensor-s1"
    train = FakeTrain(rc={"sac-env1-sensor-s1 test": 1})
    assert R.run(spec, tmp_path, launch=train, say=lambda s: None) == {"sac-env1-sensor-s0": "done",
                                                                      "sac-env1-sensor-s1": "failed"}
    assert [c for c, _ in train.calls] == ["sac-env1-sensor-s0", "sac-env1-sensor-s0 test",
                                           "sac-env1-sensor-s1", "sac-env1-sensor-s1 test"]
    assert train.calls[1][1] == [str(d0), "--episodes", "8", "--no-gif", "--out", str(d0 / "test")]
    status = R.read_status(d1)
    assert status["status"] == "done" and status["test"] == "failed" and status["test_exit_status"] == 1
    assert status["test_command"] == f"python eval.py {d1} --episodes 8 --no-gif --out {d1 / 'test'}"
    path = tmp_path / "grid.toml"
    path.write_text('name = "grid"\nalgorithms = ["sac"]\nscenes = ["env1"]\nobs = ["sensor"]\nseeds = [0, 1]\n'
                    'minutes = 2\nset = ["eval_every=5"]\ntest_episodes = 8\n')
    assert cli.main([str(path), "--out", str(tmp_path), "--dry-run"]) == 0
    assert [x.split()[0] for x in capsys.readouterr().out.splitlines()] == ["done", "untested"]
    # Again: the trained run flies its test flights only; the one whose flights are done, nothing.
    train = FakeTrain()
    assert set(R.run(spec, tmp_path, launch=train, say=lambda s: None).values()) == {"done"}
    assert [c for c, _ in train.calls] == ["sac-env1-sensor-s1 test"]
    lines = table.markdown(table.summarize(spec, tmp_path)).splitlines()
    assert lines[0].endswith("| test success (8 episodes) | test speed m/s | test jerk m/s^3 | test roll / pitch std deg |")
    assert lines[2].endswith("| 0.75 / 0.75 | 1.50 / 1.50 | 12.2 / 12.2 | 3.0, 4.5 / 3.0, 4.5 |")
    assert lines[6] == f"     python eval.py {tmp_path}/sac-env1-sensor-sS --episodes 8 --no-gif --out {tmp_path}/sac-env1-sensor-sS/test"
    # Another number of test episodes: both runs fly their test flights again, no training.
    more = S.parse({**GRID, "algorithms": ["sac"], "test_episodes": 16}, "grid.toml")
    train = FakeTrain()
    assert set(R.run(more, tmp_path, launch=train, say=lambda s: None).values()) == {"done"}
    assert [c for c, _ in train.calls] == ["sac-env1-sensor-s0 test", "sac-env1-sensor-s1 test"]
    assert train.calls[0][1][2] == "16" and R.read_status(d0)["test_episodes"] == 16


def _rows(run_dir: pathlib.Path, evals):
    """metrics.jsonl of (env steps, wall s, episodes, eval success or None) rows."""
    run_dir.mkdir(parents=True)
    with open(run_dir / "metrics.jsonl", "w") as f:
        for i, (steps, wall, eps, ok) in enumerate(evals):
            row = {"chunk": i, "env_steps": steps, "wall_s": wall, "chunk/episodes": eps}
            if ok is not None:
                row.update({"eval/success_rate": ok, "eval/obstacles_passed": 4.0 * ok})
            f.write(json.dumps(row) + "\n")


def test_the_table_by_hand(tmp_path):
    spec = S.parse({**GRID, "algorithms": ["sac"]}, "grid.toml")
    # Seed 0 first reaches 0.9 at its second evaluation (400 env steps, 41 s, 5 + 7 + 9
    # episodes), then falls back to 0.5; seed 1 never does.
    _rows(tmp_path / "sac-env1-sensor-s0", [(200, 20.0, 5, 0.0), (300, 30.0, 7, None), (400, 41.0, 9, 0.95),
                                            (600, 60.0, 3, 0.5)])
    _rows(tmp_path / "sac-env1-sensor-s1", [(200, 21.0, 6, 0.25), (400, 39.5, 6, 0.25)])
    # Seed 0's 300 episodes return 0, then 10 from the 151st: the moving mean of 100 is within
    # 10% of the rise (1) of the plateau 10 from the window holding 90 of the 10s, episode 240.
    with open(tmp_path / "sac-env1-sensor-s0" / "episodes.jsonl", "w") as f:
        for i in range(300):
            f.write(json.dumps({"episode": i, "env_step": 2 * i, "return": 0.0 if i < 150 else 10.0}) + "\n")
    summary = table.summarize(spec, tmp_path)
    (row,) = summary["rows"]
    assert row["seeds"][0]["to_90"] == {"env_steps": 400, "wall_s": 41.0, "episodes": 21.0}
    assert row["seeds"][0]["best_success"] == 0.95 and row["seeds"][1]["to_90"] is None
    assert row["seeds"][0]["plateau"]["episodes"] == 240 and row["seeds"][0]["plateau"]["env_steps"] == 478
    assert row["final_success_mean"] == pytest.approx(0.375) and row["reached_90"] == 1
    lines = table.markdown(summary).splitlines()
    assert lines[0].startswith("| row | algorithm | corridor | obs | final success (seeds 0/1) | mean | reached 90% |")
    assert lines[2] == ("| 1 | SAC | env1 | sensor | 0.50 / 0.25 | 0.38 | 1 of 2 | 400 / never | 41 / never | "
                        "21 / never | 240 / - | 2.00 / 1.00 | 600 / 400 |")
    assert lines[5] == (f"  1  python train.py --scene env1 --obs sensor --agent mlp --seed S --minutes 2 --set algo=sac "
                        f"--set eval_every=5 --out {tmp_path}/sac-env1-sensor-sS --no-progress")


def test_the_table_reports_each_eval_scenes_entry_a_suite_by_its_mean_and_worst(tmp_path):
    """A run trained with eval_scenes = ["heldout", "env1"]: its last evaluation's success on
    the suite (mean over its corridors, and the worst) and on env1, one column each, and the
    generalisation figure; a run without them reads '-'."""
    from jaxuav.sim import scene

    spec = S.parse({**GRID, "algorithms": ["sac"]}, "grid.toml")
    heldout = [f.stem for f in scene.suite_scenes("heldout")]
    for seed, worst in ((0, 0.5), (1, None)):
        run = tmp_path / f"sac-env1-sensor-s{seed}"
        _rows(run, [(200, 20.0, 5, 0.5), (400, 40.0, 5, 1.0)])
        (run / "config.json").write_text(json.dumps({"num_drones": 4, "eval_scenes": ["heldout", "env1"]}))
        if worst is None:
            continue
        rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
        for i, r in enumerate(rows):  # the first evaluation all 0; the last 1.0 but one corridor at 0.5
            r.update({f"eval_scenes/{n}/success_rate": 0.0 if i == 0 else (worst if n == "slalom" else 1.0)
                      for n in heldout + ["env1"]})
            r["eval_scenes/success_rate"] = 0.0
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    summary = table.summarize(spec, tmp_path)
    assert summary["eval_scenes"] == ["heldout", "env1"]
    got = summary["rows"][0]["seeds"][0]["eval_scenes"]
    assert got["heldout"]["mean"] == pytest.approx((len(heldout) - 0.5) / len(heldout))
    assert (got["heldout"]["worst"], got["heldout"]["worst_scene"]) == (0.5, "slalom")
    assert sorted(got["heldout"]["scenes"]) == heldout and got["env1"]["scenes"] == {"env1": 1.0}
    assert summary["rows"][0]["seeds"][1]["eval_scenes"] == {}
    lines = table.markdown(summary).splitlines()
    assert lines[0].endswith("| final success on heldout | final success on env1 |")
    mean = (len(heldout) - 0.5) / len(heldout)
    assert lines[2].endswith(f"| {mean:.2f} (worst 0.50, slalom) / - | 1.00 / - |")
    assert tmp_path / "generalisation-env1-sensor.png" in table.figures(spec, tmp_path)
    # A suite renamed since the run: its corridors, which the rows still hold, under its old name.
    gone = tmp_path / "sac-env1-sensor-s0" / "config.json"
    gone.write_text(json.dumps({"num_drones": 4, "eval_scenes": ["old_suite", "env1"]}))
    got = table.scenes_result(gone.parent, [json.loads(line) for line in
                                            (gone.parent / "metrics.jsonl").read_text().splitlines()])
    assert list(got) == ["old_suite", "env1"] and sorted(got["old_suite"]["scenes"]) == heldout
    assert got["old_suite"]["worst_scene"] == "slalom" and got["env1"]["scenes"] == {"env1": 1.0}


def test_the_command_runs_the_grid_and_writes_the_tables(tmp_path, capsys):
    path = tmp_path / "grid.toml"
    path.write_text('name = "grid"\nalgorithms = ["sac", "ppo"]\nscenes = ["env1"]\nobs = ["sensor"]\nseeds = [3]\n')
    out = tmp_path / "out"
    train = FakeTrain(rc={"ppo-env1-sensor-s3": 2}, success=0.5)
    assert cli.main([str(path), "--out", str(out)], launch=train) == 1
    assert "1 run(s) failed: ppo-env1-sensor-s3" in capsys.readouterr().err
    assert cli.main([str(path), "--out", str(out), "--dry-run"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].split()[0] == "done" and printed[1].split()[0] == "failed"
    assert cli.main([str(path), "--out", str(out)], launch=FakeTrain()) == 0
    results = json.loads((out / "results.json").read_text())
    assert [r["seeds"]["3"]["final_success"] for r in results["rows"]] == [0.5, 1.0]
    assert "| 2 | PPO | env1 | sensor | 1.00 | 1.00 | 1 of 1 | 200 | 60 | 8 | - | 4.00 | 200 |" in (out / "results.md").read_text()
    assert (out / "curves-env1-sensor.png").stat().st_size > 10_000
    # The same grid with each row's seeds in one program: refused into the folder of its
    # one-seed runs, and laid out by row into a folder of its own.
    assert cli.main([str(path), "--out", str(out), "--seeds-in-one-program"], launch=FakeTrain()) == 2
    assert "a run of this grid trained with seeds_in_one_program = false" in capsys.readouterr().err
    rows = tmp_path / "rows"
    train = FakeTrain()
    assert cli.main([str(path), "--out", str(rows), "--seeds-in-one-program"], launch=train) == 0
    assert "grid: 2 runs, a program for each of its 2 rows into" in capsys.readouterr().out
    assert [c for c, _ in train.calls] == ["sac-env1-sensor", "ppo-env1-sensor"] and "--seeds" in train.calls[0][1]
    assert R.read_status(rows / "ppo-env1-sensor" / "s3")["status"] == "done"
    assert cli.main([str(path), "--out", str(rows), "--seeds-in-one-program", "--dry-run"]) == 0
    grouped = dataclasses.replace(S.load(path), seeds_in_one_program=True)
    assert capsys.readouterr().out.splitlines() == [f"       done  {R.command(grouped, row[0], rows)}"
                                                   for row in grouped.rows()]
    path.write_text('name = "grid"\nalgorithms = ["sac"]\nscenes = ["env1"]\nobs = ["sensor"]\nseeds = 3\n')
    assert cli.main([str(path)]) == 2
    assert capsys.readouterr().err == f"error: {path}: seeds = 3: expected a non-empty list of ints\n"
