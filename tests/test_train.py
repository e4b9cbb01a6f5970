"""The training loop end to end: checkpoints, exact resume, refused checkpoints, NaN stop, CLI."""

import dataclasses
import gc
import json
import logging
import pathlib
import shutil
import signal
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxuav.envs import corridor as E
from jaxuav.training import checkpoint as ckpt
from jaxuav.training import config as C
from jaxuav.training import logs, runner
from jaxuav.training import program as T

from probe_envs import SHORT_SCENE, ArrayObs, Lasting, OneStep, Recall, probe_config
from repo_scripts import script


def probe_cfg(**kw):
    base = dict(num_drones=8, total_steps=8 * 40 * 4, random_steps=8 * 10, replay_size=8 * 64,
                iters_per_chunk=40, eval_every=2, eval_episodes=8, checkpoint_replay=True,
                env=dict(max_steps=2), net=dict(arch="mlp", mlp_hidden=32),
                sac=dict(batch_size=32, window=2, grad_updates_per_step=1, n_step=1))
    return probe_config(base, **kw)


class Stop(Exception):
    pass


def _strip(rows):
    """A row without its timings, which no two runs share."""
    return [{k: v for k, v in r.items() if k not in ("wall_s", "env_steps_per_s") and not k.startswith("time/")}
            for r in rows]


# Chunks of 20 steps (4 chunks, an evaluation and a checkpoint every 2): a resume's exactness
# shows in any length, and the runs are bound by their steps' time.
SHORT_CHUNKS = dict(total_steps=8 * 20 * 4, iters_per_chunk=20)
RESUME_CASES = {
    "mlp": (SHORT_CHUNKS, OneStep),
    # 3-step episodes against 20-step chunks: the checkpoint falls inside episodes, so the
    # actor's carried memory and the env's state mid-episode must come back exactly.
    "gtrxl": (dict(SHORT_CHUNKS, net=dict(arch="gtrxl", gtrxl=dict(d_model=16, num_layers=1, num_heads=2)),
                   env=dict(max_steps=8)), lambda: Recall(2)),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(RESUME_CASES))
def test_resume_reproduces_uninterrupted_run(tmp_path, monkeypatch, case):
    kw, make_env = RESUME_CASES[case]
    cfg = probe_cfg(**kw)
    trainers, inputs = [], []  # per fit: its trainer, and what each run_chunk call was given

    def spied(*a, make=T.make_train, **k):
        trainer, given = make(*a, **k), []
        trainers.append(trainer)
        inputs.append(given)

        def run_chunk(ts):
            given.append([(str(jax.typeof(x)), x.committed) for x in jax.tree.leaves(ts)])  # types, placement
            return trainer.run_chunk(ts)

        return dataclasses.replace(trainer, run_chunk=run_chunk)

    monkeypatch.setattr(runner, "make_train", spied)
    _, full = runner.fit(cfg, tmp_path / "full", env=make_env())
    assert len(full) == 4 and ckpt.has_checkpoint(tmp_path / "full")

    def stop_after_checkpoint(row, n):
        if row["chunk"] == 1:  # eval + checkpoint happen at chunk 1 (eval_every = 2)
            raise Stop

    with pytest.raises(Stop):
        runner.fit(cfg, tmp_path / "cut", env=make_env(), progress=stop_after_checkpoint)
    _, resumed = runner.fit(cfg, tmp_path / "cut", resume=True, env=make_env())
    assert [r["chunk"] for r in resumed] == [0, 1, 2, 3]
    assert trainers[2].run_chunk._cache_size() == 1  # the restored state and its successors: one program
    # ... and the fresh run's program, so a resume finds it in the persistent compilation cache.
    assert inputs[2][0] == inputs[0][0]
    assert _strip(resumed) == _strip(full)
    lines = (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(l)["chunk"] for l in lines] == [0, 1, 2, 3]


@pytest.mark.parametrize("ahead", ["on", "off"])
def test_the_programs_compile_once_beside_one_another_and_nothing_compiles_while_a_chunk_runs(
        tmp_path, caplog, monkeypatch, ahead):
    # `runner._compile_programs`: init, the chunk and the evaluation compiled on threads of
    # their own before init runs, then found in jit's cache by every call, so XLA compiles
    # each once; and no chunk runs before every compile is done (XLA's GPU autotuning would
    # time kernels beside it). Off: init at its call, the chunk beside the evaluation.
    monkeypatch.setenv("JAXUAV_COMPILE_AHEAD", ahead)
    futures, runs = [], []

    def on_thread(lowered, original=runner._compile_on_thread):
        futures.append(original(lowered))
        return futures[-1]

    class Chunk:  # the jitted chunk, its calls watched
        def __init__(self, jitted):
            self.jitted, self.lower = jitted, jitted.lower

        def __call__(self, ts):
            runs.append([f.done() for f in futures])
            return self.jitted(ts)

    def spied(*a, make=T.make_train, **k):
        trainer = make(*a, **k)
        return dataclasses.replace(trainer, run_chunk=Chunk(trainer.run_chunk))

    monkeypatch.setattr(runner, "_compile_on_thread", on_thread)
    monkeypatch.setattr(runner, "make_train", spied)
    # jax logs each XLA compile at DEBUG (WARNING under jax.log_compiles, a per-thread setting).
    with caplog.at_level(logging.DEBUG, logger="jax._src.dispatch"):
        _, rows = runner.fit(probe_cfg(), tmp_path / "run", env=OneStep())
    assert ["eval/return" in r for r in rows] == [False, True, False, True]
    programs = ("init", "run_chunk", "evaluate")
    threads = {p: [r.threadName for r in caplog.records if f"Finished XLA compilation of jit({p})" in r.getMessage()]
               for p in programs}
    if ahead == "on":
        assert threads == {p: ["jaxuav-compile"] for p in programs}  # each once, beside the others
        # init's, the chunk's and the evaluation's, then `_drive`'s own of the evaluation
        # (found in jit's cache); every chunk ran after all of them.
        assert len(futures) == 4 and runs == [[True] * 4] * 4
        assert rows[0]["time/compile_s"] > 0 and "time/compile_s" not in rows[1]
    else:
        assert threads == {"init": ["MainThread"], "run_chunk": ["MainThread"], "evaluate": ["jaxuav-compile"]}
        assert len(futures) == 1 and runs == [[True]] * 4
        assert "time/compile_s" not in rows[0]


def test_each_program_traces_its_env_step_and_its_update_once(monkeypatch):
    # Tracing is most of a warm start (the compiles come from the cache): the chunk's skipped
    # update needs the update's metric shapes, a rollout's buffers its records' shapes, and
    # each is read from the one trace, not from a second one.
    steps, samples = [], []

    class Counted(OneStep):
        def step(self, state, action):
            steps.append(1)
            return super().step(state, action)

    def sample(*a, original=T.R.sample_mixed, **k):
        samples.append(1)
        return original(*a, **k)

    monkeypatch.setattr(T.R, "sample_mixed", sample)
    tr = T.make_train(probe_cfg(), env=Counted())
    state = jax.eval_shape(tr.init, jax.random.PRNGKey(0))
    steps.clear()
    tr.run_chunk.trace(state)
    assert (len(steps), len(samples)) == (1, 1)
    steps.clear()
    tr.evaluate.trace(state.sac.actor, jax.random.PRNGKey(1))
    assert len(steps) == 1


def test_cublas_gemms_reach_every_program_and_leave_the_cpus_numbers_as_they_were(monkeypatch):
    # XLA's GPU compiler reads the option; the CPU's accepts and ignores it, so a chunk there
    # computes the same bits either way.
    given = {}  # id of each jitted function -> the compiler options it was jitted with

    def jit(fun, *a, original=jax.jit, **k):
        jitted = original(fun, *a, **k)
        given[id(jitted)] = k.get("compiler_options")
        return jitted

    monkeypatch.setattr(jax, "jit", jit)
    trainers = {g: T.make_train(probe_cfg(gemm=g), env=OneStep()) for g in ("triton", "cublas")}
    cfg = C.preset("cpu", gemm="cublas", eval_scenes=("env2", "env3"), eval_episodes=2)
    before = set(given)
    T.scene_evaluations(T.make_train(cfg), T.load_eval_scenes(cfg))
    flights = [given[k] for k in set(given) - before]
    monkeypatch.undo()
    off = {"xla_gpu_enable_triton_gemm": False}
    for g, tr in trainers.items():
        programs = (tr.init, tr.run_chunk, tr.evaluate, tr.run_chunks)
        assert [given[id(p)] for p in programs] == [off if g == "cublas" else None] * 4, g
    # The trainer's four programs and one flight a corridor (each world its own program).
    assert flights.count(off) == 4 + 2 and len(flights) == 6
    chunks = []
    for g, tr in trainers.items():
        ts, m = tr.run_chunk(tr.init(jax.random.PRNGKey(3)))
        chunks.append(jax.tree.leaves((ts.sac, m)))
    for a, b in zip(*chunks):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(C.ConfigError, match=r"gemm = 'cutlass': expected 'triton' or 'cublas'"):
        probe_cfg(gemm="cutlass")


@pytest.mark.slow
def test_time_limit_stops_at_a_checkpoint_and_resume_finishes_the_same_run(tmp_path):
    cfg = probe_cfg()
    # A caller that started 100 s ago: its start-up counts from then, on the call's first row.
    _, full = runner.fit(cfg, tmp_path / "full", env=OneStep(), started=time.perf_counter() - 100.0)
    once = [True, False, False, False]
    assert ["time/startup_s" in r for r in full] == ["time/init_s" in r for r in full] == once
    assert ["time/compile_s" in r for r in full] == once
    # The compiles and init are the first chunk's wall-clock, not the start-up's.
    assert full[0]["time/startup_s"] >= 100.0
    assert full[0]["time/init_s"] > 0 and full[0]["time/compile_s"] > 0
    assert full[0]["wall_s"] >= full[0]["time/compile_s"] + full[0]["time/init_s"]
    # Each row's rate covers the wall-clock since the row before (its evaluation and
    # checkpoint too), and the chunk's and the evaluation's own seconds fit inside it.
    walls = [0.0] + [r["wall_s"] for r in full]
    for r, before in zip(full, walls):
        assert C.derive(cfg).env_steps_per_chunk / r["env_steps_per_s"] == pytest.approx(r["wall_s"] - before, abs=2e-3)
        assert 0 < r["time/chunk_s"] + r.get("time/eval_s", 0.0) <= r["wall_s"] - before + 1e-3
    assert ["time/eval_s" in r for r in full] == ["eval/return" in r for r in full] == [False, True, False, True]
    _, cut = runner.fit(cfg, tmp_path / "cut", env=OneStep(), time_limit_s=0.0)
    # Past the limit after chunk 0: evaluated and checkpointed there, although eval_every is 2.
    assert [r["chunk"] for r in cut] == [0] and "eval/return" in cut[0] and cut[0]["stopped"] == "time_limit"
    assert ckpt.read_meta(tmp_path / "cut", "last")["chunk"] == 0
    _, resumed = runner.fit(cfg, tmp_path / "cut", resume=True, env=OneStep())
    assert [r["chunk"] for r in resumed] == [0, 1, 2, 3]
    assert resumed[1]["wall_s"] >= resumed[0]["wall_s"]  # the run's time over both calls
    assert ["time/startup_s" in r for r in resumed] == [True, True, False, False]  # each call's own
    assert resumed[1]["time/startup_s"] < 100.0  # counted from the call's start by default

    def without(rows, extra):
        # "best" says whether a save beat the run's earlier ones, and the cut run saved once more
        # ("stopped" in the chunk where it did).
        return [{k: v for k, v in r.items() if k not in ("best", "stopped") and not extra(k)} for r in _strip(rows)]

    assert without(resumed, lambda k: k.startswith("eval/")) == without(full, lambda k: k.startswith("eval/"))
    assert without(resumed, lambda k: False)[1:] == without(full, lambda k: False)[1:]


@pytest.fixture
def sigint(request):
    """SIGINT set to `request.param` (Ctrl-C's usual meaning by default) for one test, whatever
    this process was started with (a shell script's `cmd &` starts it with SIGINT ignored)."""
    found = signal.getsignal(signal.SIGINT)
    wanted = getattr(request, "param", signal.default_int_handler)
    signal.signal(signal.SIGINT, wanted)
    try:
        yield wanted
    finally:
        signal.signal(signal.SIGINT, found)


@pytest.mark.slow
def test_interrupt_stops_at_the_chunk_end_with_a_checkpoint_and_resume_extends(tmp_path, sigint):
    import os

    # Chunk 0 is all random actions (random_steps = one chunk): it reports no losses.
    cfg = probe_cfg(random_steps=8 * 40)
    _, full = runner.fit(cfg, tmp_path / "full", env=OneStep())
    assert not any(k.startswith("train/") for k in full[0]) and "train/critic_loss" in full[1]

    def ctrl_c_at_chunk_0(row, n):
        if row["chunk"] == 0:
            os.kill(os.getpid(), signal.SIGINT)  # what Ctrl-C sends, while chunk 1 is ahead

    _, cut = runner.fit(cfg, tmp_path / "cut", env=OneStep(), progress=ctrl_c_at_chunk_0)
    assert signal.getsignal(signal.SIGINT) is sigint  # the handler is gone again
    assert [r["chunk"] for r in cut] == [0, 1] and cut[1]["stopped"] == "interrupt"
    assert ckpt.read_meta(tmp_path / "cut", "last")["chunk"] == 1
    _, resumed = runner.fit(cfg, tmp_path / "cut", resume=True, env=OneStep())
    assert _strip([{k: v for k, v in r.items() if k != "stopped"} for r in resumed]) == _strip(full)
    # A finished run trains on with a larger total; a smaller one than it has done is refused.
    _, longer = runner.fit(cfg, tmp_path / "cut", resume=True, env=OneStep(), total_steps=cfg.total_steps * 3 // 2)
    assert [r["chunk"] for r in longer] == [0, 1, 2, 3, 4, 5] and _strip(longer[:4]) == _strip(resumed)
    assert C.from_dict(json.loads((tmp_path / "cut/config.json").read_text())).total_steps == cfg.total_steps * 3 // 2
    with pytest.raises(ValueError, match="already at"):
        runner.fit(cfg, tmp_path / "cut", resume=True, env=OneStep(), total_steps=8)


@pytest.mark.parametrize("sigint", [signal.SIG_IGN], indirect=True)
def test_a_trainer_started_with_sigint_ignored_keeps_ignoring_it(tmp_path, sigint):
    seen = []
    runner.fit(probe_cfg(total_steps=8 * 40), tmp_path / "r", env=OneStep(),
               progress=lambda row, n: seen.append(signal.getsignal(signal.SIGINT)))
    assert seen == [signal.SIG_IGN] and signal.getsignal(signal.SIGINT) is signal.SIG_IGN


def _abstract(cfg):
    tr = T.make_train(cfg, OneStep())
    return ckpt.abstract_target(cfg, jax.eval_shape(tr.init, jax.random.PRNGKey(0)))


@pytest.mark.slow
def test_checkpoint_keeps_last_and_best_and_config(tmp_path):
    cfg = probe_cfg(total_steps=8 * 40 * 8, keep_checkpoints=2)
    _, rows = runner.fit(cfg, tmp_path / "r", env=OneStep())
    last = sorted(int(p.name) for p in (tmp_path / "r/checkpoints/last").iterdir() if p.name.isdigit())
    assert last == [8 * 40 * 6, 8 * 40 * 8]
    meta = ckpt.read_meta(tmp_path / "r", "last")
    assert C.from_dict(meta["config"]) == cfg and meta["env_steps"] == last[-1]
    assert C.from_dict(json.loads((tmp_path / "r/config.json").read_text())) == cfg
    tree, _ = ckpt.restore(tmp_path / "r", _abstract(cfg), "best")
    assert int(tree["env_steps"]) in [r["env_steps"] for r in rows if r.get("best")]
    # The newest `last` moved aside (say it was corrupt): the run resumes from the one before
    # and reaches the best's step again (ties go to the later one), which it replaces; it
    # stopped there with "Checkpoint for step 2560 already exists" and no row for that chunk.
    assert ckpt.resolve(tmp_path / "r", "best")[1] == last[-1]
    shutil.move(tmp_path / "r/checkpoints/last" / str(last[-1]), tmp_path / "aside")
    _, again = runner.fit(cfg, tmp_path / "r", resume=True, env=OneStep())
    assert _strip(again) == _strip(rows) and again[-1]["best"]
    if (tmp_path / "r/tb").is_dir():  # two writers there, the config once (tensorboardX installed)
        import tb_events

        assert len(tb_events.hparams(tmp_path / "r/tb")) == 1
    assert _strip(logs.read_metrics(tmp_path / "r/metrics.jsonl")) == _strip(rows)
    assert ckpt.resolve(tmp_path / "r", "best")[1] == ckpt.resolve(tmp_path / "r", "last")[1] == last[-1]
    # An unreadable best is refused by its file, not as a bare JSON error.
    (tmp_path / "r/checkpoints/best" / str(last[-1]) / "meta/metadata").write_text("garbage")
    with pytest.raises(ckpt.CheckpointError, match=f"best/{last[-1]}/meta/metadata: .*unreadable.*aside"):
        ckpt.Checkpointer(tmp_path / "r")
    best_meta = tmp_path / "r/checkpoints/best" / str(last[-1]) / "meta/metadata"
    best_meta.write_text('{"eval": {"eval/success_rate": "high"}}')
    with pytest.raises(ckpt.CheckpointError, match="field 'eval': expected the evaluation's metrics .*'high'.*; move .*aside"):
        ckpt.Checkpointer(tmp_path / "r")
    best_meta.write_text("[1, 2]")
    with pytest.raises(ckpt.CheckpointError, match="metadata is a JSON list, not an object"):
        ckpt.read_meta(tmp_path / "r", "best")
    # A config or count missing or damaged is refused by field, in the file that holds it.
    for text, message in (('{"env_steps": 5}', "field 'config' is missing"),
                          (json.dumps({"config": meta["config"]}), "field 'env_steps' is missing"),
                          (json.dumps({**meta, "env_steps": "many"}), "field 'env_steps' = 'many': expected a count"),
                          (json.dumps({k: v for k, v in meta.items() if k != "chunk"}), "field 'chunk' is missing"),
                          (json.dumps({**meta, "chunk": -1}), "field 'chunk' = -1: expected a chunk index"),
                          (json.dumps({**meta, "config": {"num_drones": 0}}), "field 'config' holds no usable config")):
        best_meta.write_text(text)
        with pytest.raises(ckpt.CheckpointError, match=f"best/{last[-1]}/meta/metadata: {message}"):
            ckpt.read_config(tmp_path / "r", "best")


def test_best_checkpoint_ranks_success_before_obstacles(tmp_path):
    """9 of 16 successes (4 obstacles each, the other 7 crash at the first) outrank 8 of 16
    whose failures pass 3: a success-weighted sum (10 x rate + obstacles) ranked them 7.875
    against 8.5. The rank survives a restart, read back from the best's evaluation."""
    a = {"eval/success_rate": 9 / 16, "eval/obstacles_passed": (9 * 4 + 7 * 0) / 16}
    b = {"eval/success_rate": 8 / 16, "eval/obstacles_passed": (8 * 4 + 8 * 3) / 16}
    tree = {"w": np.arange(3.0)}
    saver = ckpt.Checkpointer(tmp_path)
    assert saver.save(1, tree, {"eval": a}, ckpt.eval_score(a))
    assert not saver.save(2, tree, {"eval": b}, ckpt.eval_score(b))
    assert saver.save(3, tree, {"eval": a}, ckpt.eval_score(a))  # a tie goes to the later one
    saver.close()
    again = ckpt.Checkpointer(tmp_path)
    assert again.best_score == (9 / 16, 2.25) and not again.beats_best(ckpt.eval_score(b))
    again.close()
    assert ckpt.resolve(tmp_path, "best")[1] == 3 and ckpt.read_meta(tmp_path, "best")["score"] == [9 / 16, 2.25]


def test_checkpoint_written_in_the_background_from_a_copy_and_its_errors_reach_the_caller(tmp_path, capfd):
    """`save` copies the arrays before it returns: the next chunk donates their buffers. A
    write that fails (a full disk) raises at the caller's next save, in one line naming the
    step directory, the OS's reason and the checkpoint kept; orbax's temporary directory of
    that step is removed and what was written before stays restorable."""
    import errno

    import jax.numpy as jnp

    score = {"eval/success_rate": 0.0, "eval/obstacles_passed": 1.0}
    saver = ckpt.Checkpointer(tmp_path)
    w = jnp.arange(4.0)
    saver.save(1, {"w": w}, {"eval": score}, ckpt.eval_score(score))
    w.delete()  # what donating it to the next chunk does
    saver.wait()
    state, _ = ckpt.restore(tmp_path, {"w": jax.ShapeDtypeStruct((4,), jnp.float32)}, "last")
    np.testing.assert_array_equal(np.asarray(state["w"]), np.arange(4.0))

    real = saver.last.save
    last = tmp_path / "checkpoints" / "last"

    def full_disk(step, *a, **kw):
        if step == 2:  # what orbax leaves when the disk fills mid-write
            (last / "2.orbax-checkpoint-tmp" / "state").mkdir(parents=True)
            (last / "2.orbax-checkpoint-tmp" / "state" / "part").write_bytes(b"\0" * 64)
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(step, *a, **kw)

    saver.last.save = full_disk
    capfd.readouterr()
    saver.save(2, {"w": jnp.ones(4)}, {"eval": score})  # returns: the write is in the background
    with pytest.raises(ckpt.CheckpointError) as e:
        saver.save(3, {"w": jnp.ones(4)}, {"eval": score})
    assert str(e.value) == (f"cannot write checkpoint {last / '2'}: No space left on device; "
                            f"the last good checkpoint {last / '1'} is kept")
    saver.close()  # the failure is reported once, not again on closing
    assert "Traceback" not in capfd.readouterr().err
    assert sorted(p.name for p in last.iterdir()) == ["1"]
    assert ckpt.resolve(tmp_path, "last")[1] == 1


def test_a_failed_save_names_the_reason_tensorstore_gives_and_no_checkpoint_when_none_is_kept(tmp_path):
    """TensorStore reports a full disk as a ValueError whose text carries the OS error code;
    the first checkpoint of a run failing leaves no checkpoint, and the line says so."""
    saver = ckpt.Checkpointer(tmp_path)

    def full_disk(step, *a, **kw):
        raise ValueError("RESOURCE_EXHAUSTED: Failed writing: \"x/d/fe0f\": Failed to write 7001 bytes to file 14: "
                         "No space left on device [os_error_code='28']")

    saver.last.save = full_disk
    saver.save(5, {"w": np.ones(4)}, {})
    with pytest.raises(ckpt.CheckpointError) as e:
        saver.close()
    last = tmp_path / "checkpoints" / "last"
    assert str(e.value) == (f"cannot write checkpoint {last / '5'}: No space left on device; "
                            "no checkpoint was written before it")
    assert list(last.iterdir()) == []


class _FullFile:
    """A file opened for writing on a full disk: created, but every write fails."""

    def __init__(self, f):
        self.f = f

    def write(self, text):
        import errno

        raise OSError(errno.ENOSPC, "No space left on device")

    def __getattr__(self, name):
        return getattr(self.f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()


def test_a_full_disk_at_the_start_leaves_no_partial_file_and_no_directory_it_created(tmp_path, monkeypatch):
    """A disk full at the start's writes gave a raw OSError, an empty config.json and a run
    directory holding nothing else. Now: one line naming the file and the OS's reason, the
    directories the run created are gone, and a directory that was there keeps its files as
    they were, with no temporary file beside them."""
    cfg = probe_cfg()
    trainer = T.make_train(cfg, OneStep())  # one trainer for both runs: its init compiles once
    monkeypatch.setattr(runner, "make_train", lambda *a, **k: trainer)
    real_open = pathlib.Path.open

    def full_disk(self, mode="r", *a, **kw):
        f = real_open(self, mode, *a, **kw)
        return _FullFile(f) if tmp_path in self.parents and ("w" in mode or "a" in mode) else f

    monkeypatch.setattr(pathlib.Path, "open", full_disk)
    out = tmp_path / "runs" / "r"
    with pytest.raises(runner.WriteFailed) as e:
        runner.fit(cfg, out, env=OneStep())
    assert str(e.value) == f"cannot write {out / 'config.json'}: No space left on device"
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setattr(pathlib.Path, "open", real_open)
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "config.json").write_bytes(b"{}")
    monkeypatch.setattr(pathlib.Path, "open", full_disk)
    with pytest.raises(runner.WriteFailed, match="kept/config.json: No space left on device"):
        runner.fit(cfg, kept, env=OneStep())
    assert [(p.name, p.read_bytes()) for p in kept.iterdir()] == [("config.json", b"{}")]


def test_a_tensorboard_writer_on_a_full_disk_closes_without_raising(tmp_path, monkeypatch):
    """Its close raised the OSError over the one line of the error that stopped the run (a
    metrics row that could not be written), and tensorboardX's exit hook printed it again."""
    import errno

    record_writer = pytest.importorskip("tensorboardX.record_writer")
    writer = logs.tensorboard(tmp_path)
    writer.add_scalar("a/b", 1.0, 0)

    def full_disk(self):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(record_writer.RecordWriter, "flush", full_disk)
    logs.close_tensorboard(writer)
    for file_writer in writer.all_writers.values():
        file_writer.event_writer.close()  # what the exit hook runs


def test_metrics_file_cut_mid_write_loses_only_its_last_line(tmp_path, capsys):
    path = tmp_path / "metrics.jsonl"
    rows = [{"chunk": 0, "env_steps": 8}, {"chunk": 1, "env_steps": 16}]
    text = "".join(json.dumps(r) + "\n" for r in rows)
    path.write_text(text + '{"chunk": 2, "env_st')
    assert logs.read_metrics(path) == rows
    assert "line 3 was cut off" in capsys.readouterr().err
    path.write_text(text)
    assert logs.read_metrics(path) == rows and logs.read_metrics(tmp_path / "none.jsonl") == []
    path.write_text(json.dumps(rows[0]) + "\nnot json\n" + json.dumps(rows[1]) + "\n")
    with pytest.raises(ValueError, match="metrics.jsonl: line 2 is not a metrics row"):
        logs.read_metrics(path)


def _refused_in_one_line(capfd, caplog, match, restore):
    """`restore()` raises one short CheckpointError line, and orbax's other reads, still in
    flight when the first one failed, print nothing (they printed thousands of lines of
    tracebacks: "Event loop is closed", coroutines and tasks whose exception nobody read)."""
    capfd.readouterr()
    caplog.clear()
    with pytest.raises(ckpt.CheckpointError, match=match) as e:
        restore()
    assert len(str(e.value)) < 500 and "\n" not in str(e.value), str(e.value)
    time.sleep(1.0)  # what a late read would print, and what it would leave to collect
    gc.collect()
    err = capfd.readouterr().err
    assert "Traceback" not in err and "Event loop is closed" not in err, err[:2000]
    assert not [r for r in caplog.records if "never retrieved" in r.getMessage()]
    return str(e.value)


@pytest.mark.slow
@pytest.mark.filterwarnings("error::pytest.PytestUnraisableExceptionWarning")
def test_mismatched_checkpoint_is_refused(tmp_path, capfd, caplog):
    cfg = probe_cfg(total_steps=8 * 40 * 2)
    runner.fit(cfg, tmp_path / "r", env=OneStep())
    other = probe_cfg(total_steps=8 * 40 * 2, net=dict(mlp_hidden=48))
    message = _refused_in_one_line(capfd, caplog, "does not match|expected",
                                   lambda: ckpt.restore(tmp_path / "r", _abstract(other), "last"))
    assert "strict" not in message, message  # orbax's advice on arguments no user of the CLIs can pass


@pytest.mark.slow
@pytest.mark.filterwarnings("error::pytest.PytestUnraisableExceptionWarning")
def test_corrupt_checkpoint_is_refused(tmp_path, capfd, caplog):
    cfg = probe_cfg(total_steps=8 * 40 * 4)  # two checkpoints: 640 and 1280
    runner.fit(cfg, tmp_path / "r", env=OneStep())
    d, step = ckpt.resolve(tmp_path / "r", "last")
    files = [p for p in (d / str(step) / "state").rglob("*") if p.is_file() and p.stat().st_size > 64]
    assert files
    for p in files:
        p.write_bytes(b"\0garbage" * 8)
    _refused_in_one_line(capfd, caplog, str(step), lambda: ckpt.restore(tmp_path / "r", _abstract(cfg), "last"))
    # A refused resume writes nothing: config.json keeps the run's total, not the asked one.
    before = (tmp_path / "r/config.json").read_text()
    with pytest.raises(ckpt.CheckpointError, match=f"corrupt.*move .*last/{step} aside .*from env step {step // 2}"):
        runner.fit(cfg, tmp_path / "r", resume=True, env=OneStep(), total_steps=cfg.total_steps * 2)
    assert (tmp_path / "r/config.json").read_text() == before
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ValueError, match="file/run: cannot create the run directory"):
        runner.fit(cfg, blocker / "run", env=OneStep())
    with pytest.raises(ckpt.CheckpointError, match="no such"):
        ckpt.resolve(tmp_path / "nothing")


def test_a_flipped_bit_is_refused_by_the_checkpoints_checksums(tmp_path, capfd, caplog):
    """One flipped bit in the largest file of a checkpoint's state changed a weight silently;
    every step directory now records its files' SHA-256, and a restore (whole or partial, as
    eval.py reads) refuses a file that differs, naming it."""
    cfg = probe_cfg(total_steps=8 * 40 * 2)
    runner.fit(cfg, tmp_path / "r", env=OneStep())
    for which in ("last", "best"):
        d, step = ckpt.resolve(tmp_path / "r", which)
        recorded = json.loads((d / str(step) / ckpt.CHECKSUMS).read_text())["sha256"]
        assert {"state", "meta", "policy"} <= {k.split("/")[0] for k in recorded}
    ckpt.restore(tmp_path / "r", _abstract(cfg), "last")  # intact: restores
    d, step = ckpt.resolve(tmp_path / "r", "last")
    largest = max((f for f in (d / str(step) / "state").rglob("*") if f.is_file()), key=lambda f: f.stat().st_size)
    data = bytearray(largest.read_bytes())
    data[len(data) // 2] ^= 0x10
    largest.write_bytes(bytes(data))
    rel = str(largest.relative_to(d / str(step)))
    message = _refused_in_one_line(capfd, caplog, "differs from the checksum",
                                   lambda: ckpt.restore(tmp_path / "r", _abstract(cfg), "last"))
    assert rel in message, message
    abstract_actor = _abstract(cfg)["sac"].actor
    with pytest.raises(ckpt.CheckpointError, match=f"corrupt: {rel} differs"):
        ckpt.restore_part(tmp_path / "r", "['sac'].actor", abstract_actor, "last")


def test_an_unfinished_step_directory_is_refused_before_anything_is_written(tmp_path):
    """An empty checkpoints/last/<step> (left by hand or a copy cut short) made orbax refuse
    to save that step only after training up to it, with a metrics row already written."""
    cfg = probe_cfg(total_steps=8 * 40 * 2)
    runner.fit(cfg, tmp_path / "r", env=OneStep())
    run = tmp_path / "r"
    stray = run / "checkpoints/last/960"
    stray.mkdir()
    before = {f: (run / f).read_text() for f in ("config.json", "metrics.jsonl")}
    with pytest.raises(ckpt.CheckpointError, match="last/960: an unfinished checkpoint .no 'meta' and 'state'.*move it aside"):
        runner.resume_config(run, cfg.total_steps * 2)
    with pytest.raises(ckpt.CheckpointError, match="last/960: an unfinished checkpoint"):
        runner.fit(cfg, run, resume=True, env=OneStep(), total_steps=cfg.total_steps * 2)
    assert {f: (run / f).read_text() for f in before} == before
    with pytest.raises(ckpt.CheckpointError, match="last/960: an unfinished checkpoint .no 'meta'.: nothing to restore"):
        ckpt.resolve(stray)
    for d in (run / "checkpoints/best").iterdir():
        shutil.rmtree(d)
    with pytest.raises(ckpt.CheckpointError, match="checkpoints/best: holds no finished checkpoint"):
        ckpt.resolve(run / "checkpoints/best")
    stray.rmdir()
    assert ckpt.resolve(run, "best")[0].name == "last"  # a run with no best falls back to its last


@pytest.mark.slow
def test_nan_stops_training_and_keeps_last_good_checkpoint(tmp_path, caplog):
    # Learning starts at chunk 1; an absurd step size then drives the losses to inf/NaN.
    cfg = probe_cfg(total_steps=8 * 40 * 4, eval_every=1, random_steps=8 * 40,
                    sac=dict(batch_size=32, window=2, learning_rate=1e30, max_grad_norm=0.0))
    with pytest.raises(runner.TrainingDiverged, match="train/critic_loss") as e:
        runner.fit(cfg, tmp_path / "r", env=OneStep())
    assert "last good checkpoint" in str(e.value)
    meta = ckpt.read_meta(tmp_path / "r", "last")
    assert meta["chunk"] == 0
    caplog.clear()
    tree, _ = ckpt.restore(tmp_path / "r", _abstract(cfg), "last")
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(tree["sac"]))
    # Restoring is read-only on purpose; orbax's warnings about it are not passed on.
    assert not [r for r in caplog.records if "read only" in r.getMessage() or "read_only" in r.getMessage()]


def test_config_overrides_and_errors():
    cfg = C.override(C.preset("cpu_gtrxl"), ["sac.learning_rate=1e-4", "num_drones=4", "env.camera.height=72",
                                       "env.camera.width=128"])
    assert cfg.sac.learning_rate == 1e-4 and cfg.num_drones == 4 and cfg.env.camera.shape == (72, 128)
    assert C.from_dict(json.loads(C.to_json(cfg))) == cfg
    written_before_burn_in = json.loads(C.to_json(cfg))
    del written_before_burn_in["sac"]["burn_in"]
    assert C.from_dict(written_before_burn_in) == cfg
    with pytest.raises(ValueError, match="unknown field"):
        C.override(cfg, ["sac.lr=1"])
    with pytest.raises(ValueError, match="net.arch = 'ppo'"):
        C.preset("cpu_gtrxl", net={"arch": "ppo"})
    with pytest.raises(ValueError, match="preset"):
        C.preset("tpu")
    # Values of the wrong type are refused by field name, before any validation compares them.
    for assignment, message in (("sac.batch_size=abc", "sac.batch_size = 'abc': expected an integer"),
                                ("num_drones=2.5", "num_drones = 2.5: expected an integer"),
                                ("sac.learning_rate=fast", "sac.learning_rate = 'fast': expected a finite number"),
                                ("sac.reward_scale=true", "sac.reward_scale = True: expected a finite number"),
                                ("env.rewards.v_min=NaN", "env.rewards.v_min = nan: expected a finite number"),
                                ("checkpoint_replay=1", "checkpoint_replay = 1: expected true or false"),
                                ("net.arch=3", "net.arch = 3: expected a string"),
                                ("env.camera.mount_pos=[0, 1]", "env.camera.mount_pos = [0, 1]: expected 3 values"),
                                ("env.z_band=7", "env.z_band = 7: expected a list"),
                                ("sac=3", "sac = 3: expected a table")):
        with pytest.raises(ValueError) as e:
            C.override(cfg, [assignment])
        assert message in str(e.value), (assignment, str(e.value))
    # Values of the right type but outside their range are refused by name too (a zero
    # eval_every divided by zero after a chunk; a negative alpha gave NaN at the first update).
    for assignment, message in (("eval_every=0", "eval_every = 0: expected >= 1"),
                                ("keep_checkpoints=0", "keep_checkpoints = 0: expected >= 1"),
                                ("random_steps=-5", "random_steps = -5: expected >= 0"),
                                ("env.camera.height=-5", "env.camera.height = -5: expected a positive integer"),
                                ("env.obs=multimodal", "env.camera = 72 x 128: too small for the paper's CNN (Table 1)"),
                                ("net.mlp_hidden=0", "net.mlp_hidden = 0: expected >= 1"),
                                ("net.cnn_chunk=-1", "net.cnn_chunk = -1: expected >= 0"),
                                ("net.cnn_conv=fft", "net.cnn_conv = 'fft': expected 'xla' or 'patches'"),
                                ("sac.init_alpha=-1", "sac.init_alpha = -1.0: expected > 0"),
                                ("sac.learning_rate=0", "sac.learning_rate = 0.0: expected > 0"),
                                ("sac.gamma=1", "sac.gamma = 1.0: expected in [0, 1)"),
                                ("sac.tau=5", "sac.tau = 5.0: expected in (0, 1]"),
                                ("sac.lr_decay_rate=0", "sac.lr_decay_rate = 0.0: expected in (0, 1]"),
                                ("sac.max_grad_norm=-1", "sac.max_grad_norm = -1.0: expected >= 0"),
                                ("sac.burn_in=-1", "sac.burn_in = -1: expected >= 0"),
                                ("sac.n_step=0", "sac.n_step = 0: expected >= 1"),
                                ("net.gtrxl.num_heads=5", "net.gtrxl.d_model = 48: expected a multiple of num_heads = 5"),
                                ("net.dtype=float64x", "net.dtype = 'float64x': expected 'float32' or 'bfloat16'"),
                                ("env.max_steps=5", "sac.window = 8: longer than an episode (env.max_steps = 5)"),
                                ("sac.batch_size=50000", "sac.batch_size = 50000: more windows than the replay holds")):
        with pytest.raises(ValueError) as e:
            C.override(cfg, [assignment])
        assert message in str(e.value), (assignment, str(e.value))
    with pytest.raises(ValueError, match="sac.burn_in = 4: only the GTrXL agent has a history"):
        C.override(cfg, ["sac.burn_in=4", "net.arch=mlp"])
    # the cpu preset: window 8, n_step 10
    assert C.derive(C.override(cfg, ["sac.burn_in=4"])).sequence_length == 4 + 8 + 10
    assert C.derive(C.override(cfg, ["sac.n_step=5", "net.arch=mlp"])).sequence_length == 1 + 5
    assert C.override(cfg, ["net.cnn_chunk=0"]).net.cnn_chunk == 0
    assert C.override(cfg, ["net.cnn_conv=patches"]).net.cnn_conv == "patches"
    assert C.override(cfg, ["sac.target_entropy=null"]).sac.target_entropy is None
    assert C.override(cfg, ["sac.target_entropy=-2"]).sac.target_entropy == -2.0
    # A whole section sets the fields it names and keeps the preset's others (it replaced them
    # all with the dataclass defaults: batch 256 and window 16 in place of the cpu preset's).
    merged = C.override(cfg, ['sac={"gamma": 0.9}'])
    assert merged.sac == dataclasses.replace(cfg.sac, gamma=0.9)
    with pytest.raises(ValueError, match="gama"):
        C.override(cfg, ['sac={"gama": 0.9}'])


def test_progress_line_reports_losses_only_once_updates_run():
    row = {"env_steps": 160, "env_steps_per_s": 12.4, "chunk/episodes": 3.0, "episode/success": 0.25,
           "episode/return": -2.5, "chunk/learning_fraction": 0.0, "train/critic_loss": 0.0, "train/alpha": 0.0}
    describe = script("train")._describe
    assert describe(row) == "step 160: 12 sps, 3 ep, success 0.25, return -2.50, random actions, no updates yet"
    row.update({"chunk/learning_fraction": 0.5, "train/critic_loss": 1.25, "train/alpha": 0.2,
                "eval/success_rate": 0.5, "eval/obstacles_passed": 1.5, "eval/first_obstacle_rate": 0.75})
    assert describe(row) == ("step 160: 12 sps, 3 ep, success 0.25, return -2.50, critic 1.250, alpha 0.200"
                             " | eval success 0.50, obstacles 1.50, first obstacle 0.75")
    row["train/bc_loss"] = 0.5  # with DAgger
    assert "alpha 0.200, bc 0.500 | eval" in describe(row)


def test_cli_refuses_bad_scene(tmp_path, capsys):
    cli = script("train")
    bad = tmp_path / "bad.toml"
    bad.write_text("[corridor]\nlength = 10.0\n")
    assert cli.main(["--scene", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "missing required field" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()  # a run that cannot start leaves no run directory behind
    assert cli.main(["--scene", str(bad), "--set", "random_steps=5000", "--steps", "4000", "--out", str(tmp_path / "o")]) == 2
    assert "note: random_steps = 5000 >= 4000 env steps: the whole run takes random actions" in capsys.readouterr().err
    assert cli.main(["--set", "sac.batch_size=abc", "--out", str(tmp_path / "o")]) == 2
    assert "sac.batch_size = 'abc'" in capsys.readouterr().err
    assert cli.main(["--scene", "", "--out", str(tmp_path / "o")]) == 2
    assert "scene '': empty name" in capsys.readouterr().err
    assert cli.main(["--minutes", "0", "--out", str(tmp_path / "o")]) == 2
    assert "--minutes 0" in capsys.readouterr().err
    assert cli.main(["--resume", "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err
    assert "never" in err and "Traceback" not in err


def test_cli_seeds_are_a_run_each_and_refused_where_they_cannot_share_a_program(tmp_path, capsys):
    cli = script("train")
    assert cli.main(["--seeds", "3", "4", "--set", "sac.gamma=0.98", "--print-config"]) == 0
    text, dec, printed = capsys.readouterr().out, json.JSONDecoder(), []
    while text.strip():
        cfg, end = dec.raw_decode(text.lstrip())
        printed.append(cfg)
        text = text.lstrip()[end:]
    assert [c["seed"] for c in printed] == [3, 4] and {c["sac"]["gamma"] for c in printed} == {0.98}
    assert {json.dumps({**c, "seed": 0}, sort_keys=True) for c in printed} == {json.dumps({**printed[0], "seed": 0},
                                                                                          sort_keys=True)}
    out = tmp_path / "o"
    assert cli.main(["--seed", "1", "--seeds", "3", "4", "--out", str(out)]) == 2
    assert "--seed and --seeds: give one of them" in capsys.readouterr().err
    assert cli.main(["--seeds", "3", "3", "--out", str(out)]) == 2
    assert "--seeds 3 3: each seed once" in capsys.readouterr().err
    assert cli.main(["--seeds", "3", "4", "--out", str(out), "--resume"]) == 2  # nothing to resume
    err = capsys.readouterr().err
    assert str(out / "s3") in err and "Traceback" not in err
    assert not (out / "s3").exists()


def test_cli_resume_of_a_complete_run_and_a_hard_interrupt(tmp_path, capsys, monkeypatch):
    cli = script("train")
    cfg = probe_cfg(total_steps=8 * 40 * 2)
    runner.fit(cfg, tmp_path / "r", env=OneStep())
    assert cli.main(["--out", str(tmp_path / "r"), "--resume"]) == 0
    assert "the run is complete (640 env steps)" in capsys.readouterr().out
    assert cli.main(["--out", str(tmp_path / "r"), "--resume", "--steps", "320"]) == 2
    assert "total_steps = 320: the run in" in capsys.readouterr().err
    (tmp_path / "afile").write_text("")
    assert cli.main(["--out", str(tmp_path / "afile")]) == 2
    assert "is a file" in capsys.readouterr().err

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "fit", interrupted)
    # Before the first checkpoint there is nothing to resume, and the line says so.
    assert cli.main(["--out", str(tmp_path / "new")]) == 130
    err = capsys.readouterr().err
    assert "interrupted before the first checkpoint: no checkpoint was written yet" in err
    assert "saved so far" not in err and "--resume" not in err and "Traceback" not in err
    # After one, the checkpoints are kept and the run resumes from them.
    assert cli.main(["--out", str(tmp_path / "r"), "--resume", "--steps", "960"]) == 130
    err = capsys.readouterr().err
    assert f"the checkpoints saved so far are kept in {tmp_path / 'r' / 'checkpoints'}" in err
    assert f"continue with: python train.py --out {tmp_path / 'r'} --resume" in err


def test_cli_reports_a_full_disk_in_one_line(tmp_path, capsys, monkeypatch):
    import errno

    cli = script("train")
    target = tmp_path / "new" / "checkpoints" / "last"

    def full_disk(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(target))

    monkeypatch.setattr(cli, "fit", full_disk)
    assert cli.main(["--out", str(tmp_path / "new")]) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"error: {target}: No space left on device"

    def written(cfg, out, **k):
        return None, [{"chunk": 0, "env_steps": 8}]

    def no_room(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "new" / "curves.png"))

    monkeypatch.setattr(cli, "fit", written)
    monkeypatch.setattr(cli.plots, "training_curves", no_room)
    assert cli.main(["--out", str(tmp_path / "new")]) == 0
    err = capsys.readouterr().err
    assert f"warning: {tmp_path / 'new' / 'curves.png'}: No space left on device; the run's checkpoints" in err
    assert "Traceback" not in err


def test_a_checkpoint_whose_config_differs_from_config_json_is_refused_as_mismatched(tmp_path, capsys):
    """A hand-edited num_drones in the last checkpoint's metadata made `--resume --steps 9600`
    call the run complete at 8000 and ask for N > 8000; it is refused by field, with both
    values, before anything is written. total_steps, the one field a resume may change, may
    differ."""
    run = tmp_path / "r"
    run.mkdir()
    cfg = probe_cfg(total_steps=8000)  # 25 chunks of 320 env steps
    (run / "config.json").write_text(C.to_json(cfg))
    saver = ckpt.Checkpointer(run)
    edited = C.to_dict(cfg)
    edited["num_drones"] = 16
    saver.save(8000, {"w": np.ones(3)}, {"config": edited, "chunk": 24, "env_steps": 8000})
    saver.close()
    before = (run / "config.json").read_text()
    assert script("train").main(["--out", str(run), "--resume", "--steps", "9600"]) == 2
    out, err = capsys.readouterr()
    assert "complete" not in out
    assert (f"error: {run / 'checkpoints/last/8000/meta/metadata'}: field 'config.num_drones' = 16 does not "
            f"match num_drones = 8 in {run / 'config.json'}: a mismatched checkpoint") in err
    assert (run / "config.json").read_text() == before
    # The same config but for its total resumes (here: as complete).
    (run / "config.json").write_text(C.to_json(C.replace_steps(C.from_dict(edited), 4000)))
    assert runner.resume_config(run, 9600)[0] == C.replace_steps(C.from_dict(edited), 9600)


def test_cli_default_preset_follows_the_backend_agent_and_obs(tmp_path, monkeypatch):
    cli = script("train")
    seen = []

    def record(cfg, *a, **k):
        seen.append(cfg)
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "fit", record)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    for i, argv in enumerate([[], ["--agent", "mlp"], ["--set", "net.arch=mlp"], ["--agent", "mlp", "--obs", "multimodal"],
                              ["--preset", "gpu", "--agent", "mlp"], ["--set", "env.obs=multimodal"],
                              ["--obs", "multimodal", "--set", "encoder=end_to_end"]]):
        assert cli.main(argv + ["--out", str(tmp_path / str(i))]) == 130
    got = [(c.net.arch, c.env.obs, c.sac.grad_updates_per_step, c.num_drones, c.encoder) for c in seen]
    assert got == [("gtrxl", "sensor", 4, 1024, None), ("mlp", "sensor", 16, 1024, None),
                   ("mlp", "sensor", 16, 1024, None), ("mlp", "multimodal", 4, 1024, "auto"),
                   ("mlp", "sensor", 4, 1024, None), ("gtrxl", "multimodal", 4, 1024, "auto"),
                   ("gtrxl", "multimodal", 4, 256, None)]
    # On the CPU: MLP-SAC with demonstrations by default; GTrXL-SAC or a camera take cpu_gtrxl.
    seen.clear()
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    for i, argv in enumerate([[], ["--agent", "gtrxl"], ["--set", "net.arch=gtrxl"], ["--obs", "multimodal"]]):
        assert cli.main(argv + ["--out", str(tmp_path / f"cpu{i}")]) == 130
    got = [(c.net.arch, c.env.obs, c.sac.grad_updates_per_step, c.demos) for c in seen]
    assert got == [("mlp", "sensor", 4, 16), ("gtrxl", "sensor", 1, 0), ("gtrxl", "sensor", 1, 0),
                   ("gtrxl", "multimodal", 1, 0)]


def test_default_preset_and_replay_checkpointing_by_size():
    assert C.default_preset("cpu") == "cpu" == C.default_preset("cpu", "sensor", "mlp")
    assert C.default_preset("cpu", "sensor", "gtrxl") == "cpu_gtrxl" == C.default_preset("cpu", "multimodal", "mlp")
    # cpu is cpu_gtrxl with MLP-SAC, layer-normalised critics, 4 updates a step at a decaying
    # learning rate, gamma 0.995, n-step 20, starts spread along the corridor, 16 expert
    # episodes and 96,000 env steps, nothing else.
    cpu, gtrxl = C.to_dict(C.preset("cpu")), C.to_dict(C.preset("cpu_gtrxl"))
    assert (cpu["sac"].pop("gamma"), gtrxl["sac"].pop("gamma"), cpu["sac"].pop("n_step"), gtrxl["sac"].pop("n_step")) == (
        0.995, 0.99, 20, 10)
    assert (cpu["env"].pop("spread_starts"), gtrxl["env"].pop("spread_starts")) == (0.8, 0.0)
    assert (cpu.pop("demos"), gtrxl.pop("demos"), cpu.pop("total_steps"), gtrxl.pop("total_steps")) == (16, 0, 96_000, 32_000)
    assert cpu["net"].pop("arch") == "mlp" and gtrxl["net"].pop("arch") == "gtrxl"
    assert cpu["net"].pop("critic_layer_norm") and not gtrxl["net"].pop("critic_layer_norm")
    assert cpu["sac"].pop("grad_updates_per_step") == 4 and gtrxl["sac"].pop("grad_updates_per_step") == 1
    assert (cpu["sac"].pop("lr_schedule"), cpu["sac"].pop("lr_decay_steps")) == ("exponential", 8_000)
    gtrxl["sac"].pop("lr_schedule"), gtrxl["sac"].pop("lr_decay_steps")
    assert cpu == gtrxl
    assert C.default_preset("gpu") == "gpu" and C.default_preset("gpu", "sensor", "gtrxl") == "gpu"
    assert C.default_preset("gpu", "sensor", "mlp") == "gpu_mlp"
    assert C.default_preset("gpu", "multimodal") == "gpu_encoder" == C.default_preset("gpu", "multimodal", "mlp")
    assert C.default_preset("gpu", "multimodal", end_to_end=True) == "gpu_images"
    # gpu_encoder is the gpu recipe with the camera read through the cache's encoder, the
    # demonstrations, layer-normalised critics and the observer, nothing else.
    gpu, enc = C.to_dict(C.preset("gpu", env={"obs": "multimodal"})), C.to_dict(C.preset("gpu_encoder"))
    assert (enc.pop("demos"), enc.pop("encoder"), gpu.pop("demos"), gpu.pop("encoder")) == (64, "auto", 0, None)
    assert (enc["env"].pop("observer"), gpu["env"].pop("observer")) == (0.3, 0.0)
    assert enc["net"].pop("critic_layer_norm") and not gpu["net"].pop("critic_layer_norm")
    assert enc == gpu
    # gpu_mlp is the gpu recipe with MLP-SAC and 16 updates a step, nothing else.
    gpu, mlp = C.to_dict(C.preset("gpu", net={"arch": "mlp"})), C.to_dict(C.preset("gpu_mlp"))
    assert mlp["sac"].pop("grad_updates_per_step") == 16 and gpu["sac"].pop("grad_updates_per_step") == 4
    assert mlp == gpu
    key = jax.random.PRNGKey(0)

    def replay_of(cfg):
        return jax.eval_shape(T.make_train(cfg).init, key)

    # The replay as allocated: uint8 frames, float32 states; 300,000 frames of 144 x 256 in gpu_images.
    images = replay_of(C.preset("gpu_images"))
    assert images.replay.data["obs"]["image"].dtype == np.uint8
    assert 300_000 * 144 * 256 <= ckpt.replay_bytes(images) < 1.05 * 300_000 * 144 * 256
    cpu = C.preset("cpu_gtrxl")
    sensor = replay_of(cpu)
    assert ckpt.replay_bytes(sensor) < ckpt.AUTO_REPLAY_BYTES and ckpt.includes_replay(cpu, sensor)
    assert not ckpt.includes_replay(C.preset("gpu_images"), images)
    assert ckpt.includes_replay(C.preset("gpu_images", checkpoint_replay=True), images)
    assert not ckpt.includes_replay(C.override(cpu, ["checkpoint_replay=false"]), sensor)


@pytest.mark.slow
def test_resume_without_the_replay_keeps_learning_state(tmp_path):
    cfg = probe_cfg(checkpoint_replay=False)
    _, cut = runner.fit(cfg, tmp_path / "r", env=OneStep(), time_limit_s=0.0)
    assert ckpt.read_meta(tmp_path / "r", "last")["replay"] is False
    tr = T.make_train(cfg, OneStep())
    shapes = jax.eval_shape(tr.init, jax.random.PRNGKey(cfg.seed))
    tree, _ = ckpt.restore(tmp_path / "r", ckpt.state_tree(shapes, False), "last")
    assert "replay" not in tree and int(tree["env_steps"]) == cut[0]["env_steps"] > 0
    _, resumed = runner.fit(cfg, tmp_path / "r", resume=True, env=OneStep())
    assert [r["chunk"] for r in resumed] == [0, 1, 2, 3]
    assert resumed[1]["env_steps"] == 2 * cut[0]["env_steps"]
    # Updates wait for the refilled replay to hold random_steps (80) transitions: rows 10-40.
    assert resumed[0]["chunk/learning_fraction"] == pytest.approx(30 / 40)
    assert resumed[1]["chunk/learning_fraction"] == pytest.approx(31 / 40)


@pytest.mark.slow
def test_chunk_reward_per_step_counts_flown_steps_only():
    # OneStep: each flight step ends its episode and the next step only resets (reward 0), so
    # half of the chunk's steps are resets; over the flown ones the mean reward is the mean
    # episode return.
    tr = T.make_train(probe_cfg(random_steps=8 * 400), env=OneStep())
    _, m = jax.jit(tr.run_chunk)(tr.init(jax.random.PRNGKey(0)))
    assert float(m["chunk/episodes"]) == 8 * 40 / 2
    assert float(m["chunk/reward_per_step"]) == pytest.approx(float(m["episode/return"]), rel=1e-5)
    assert float(m["episode/return"]) < 0.9  # random actions on [-1, 1]: far from the best return, 1


def test_a_rollouts_last_states_are_those_each_episode_acted_from_last():
    """Episodes of L = 1 to 3 steps (obs (L, t)): each one's last state is the one at t = L - 1,
    from which it took its final step (training's evaluation shows its camera frame)."""
    from jaxuav.envs.rollout import rollout

    policy = (lambda s: jnp.zeros(()), lambda carry, s, first: (jnp.zeros(1), carry))
    out = jax.jit(lambda k: rollout(Lasting(3), policy, k, 16, 12))(jax.random.PRNGKey(5))
    length, t = np.asarray(out["last"].obs["state"]).T
    assert set(length.tolist()) == {1.0, 2.0, 3.0}
    np.testing.assert_array_equal(t, length - 1)
    np.testing.assert_array_equal(out["end_step"], length - 1)


@pytest.mark.slow
def test_evaluation_stops_when_its_last_episode_ends_with_the_full_rollouts_metrics():
    # Episodes of 1-3 steps under a 12-step limit: the rollout stops at the longest one, and
    # its metrics are those of a plain loop over all 12 decisions.
    cfg = probe_cfg(env=dict(max_steps=12), eval_episodes=16)
    tr = T.make_train(cfg, env=Lasting(3))
    actor = tr.init(jax.random.PRNGKey(0)).sac.actor
    key = jax.random.PRNGKey(5)
    got = jax.device_get(tr.evaluate(actor, key))

    e = cfg.eval_episodes
    s = jax.vmap(tr.eval_env.reset)(jax.random.split(key, e))
    lengths = np.asarray(s.obs["state"][:, 0])
    mem = jax.tree.map(lambda x: np.broadcast_to(x, (e,) + x.shape), tr.nets.actor_init_memory())
    decide = jax.jit(jax.vmap(lambda o, f, m: tr.act(actor, o, f, m, None, True)))
    first, ended, ret = np.ones(e, bool), np.zeros(e, bool), np.zeros(e)
    final = {}
    for _ in range(cfg.env.max_steps):
        a, mem = decide(s.obs, first, mem)
        s = jax.vmap(tr.eval_env.step)(s, a)
        ret += np.where(ended, 0.0, np.asarray(s.reward))
        new = (np.asarray(s.done) > 0) & ~ended
        for k, v in s.metrics.items():
            final[k] = np.where(new, np.asarray(v), final.get(k, np.zeros(e)))
        ended |= new
        first = np.zeros(e, bool)
    assert ended.all() and lengths.max() == 3 and lengths.min() == 1
    assert float(got["eval/decisions"]) == 3.0
    np.testing.assert_allclose(float(got["eval/return"]), ret.mean(), rtol=1e-6)
    np.testing.assert_allclose(float(got["eval/steps"]), final["episode/steps"].mean(), rtol=1e-6)
    np.testing.assert_allclose(float(got["eval/steps"]), lengths.mean(), rtol=1e-6)
    assert float(got["eval/ended_fraction"]) == 1.0


def test_spread_starts_train_only():
    tr = T.make_train(C.preset("cpu_gtrxl", env={"spread_starts": 0.25}))
    assert tr.env.env.config.spread_starts == 0.25
    assert tr.eval_env.config.spread_starts == 0.0  # evaluation always flies from the paper's start
    with pytest.raises(ValueError, match="only a CorridorEnv"):
        T.make_train(probe_cfg(env=dict(spread_starts=0.25)), env=OneStep())
    with pytest.raises(ValueError, match="spread_starts"):
        C.preset("cpu_gtrxl", env={"spread_starts": -0.1})


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_evaluations_fly_without_the_privileged_vector(algo):
    """A privileged critic's training env holds 'privileged'; the evaluation env, which flies
    the actor alone, does not (no probe clearances a decision)."""
    cfg = C.override(C.preset("cpu_ppo" if algo == "ppo" else "cpu"), ["net.critic_obs=privileged"])
    tr = T.make_train(cfg)
    assert tr.env.observation_size == {"state": (10,), "privileged": (E.PRIVILEGED_SIZE,)}
    assert tr.eval_env.observation_size == {"state": (10,)} and tr.eval_env.world is tr.env.env.world


def test_a_privileged_critic_on_an_array_observation_is_refused_by_name():
    from jaxuav.fields import ConfigError

    with pytest.raises(ConfigError, match=r"net.critic_obs = 'privileged': .* \(it is one array of 2\)"):
        T.make_train(probe_cfg(net=dict(critic_obs="privileged")), env=ArrayObs())


def test_reward_coefficients_from_the_config_reach_both_envs():
    cfg = C.override(C.preset("cpu_gtrxl"), ["env.rewards.r2_progress=1", "env.rewards.collision_penalty=-5"])
    rewards = cfg.env.rewards
    assert rewards.r2_progress == 1.0 and isinstance(rewards.r2_progress, float)
    assert rewards.collision_penalty == -5.0 and rewards.pass_base == 2.0
    assert C.from_dict(json.loads(C.to_json(cfg))) == cfg
    written_before_burn_in = json.loads(C.to_json(cfg))
    del written_before_burn_in["sac"]["burn_in"]
    assert C.from_dict(written_before_burn_in) == cfg
    old = C.to_dict(C.preset("cpu_gtrxl"))
    del old["env"]["rewards"]  # a config.json without the section: the paper's rewards
    assert C.from_dict(old).env.rewards == C.preset("cpu_gtrxl").env.rewards
    tr = T.make_train(cfg)
    assert tr.env.env.config.rewards == rewards and tr.eval_env.config.rewards == rewards
    with pytest.raises(ValueError, match="env.rewards.r2_progress = 2"):
        C.override(cfg, ["env.rewards.r2_progress=2"])
    with pytest.raises(ValueError, match="unknown field 'env.rewards.r9'"):
        C.override(cfg, ["env.rewards.r9=1"])


def test_network_sizes_follow_the_config():
    def spec(cfg):
        return C.derive(cfg, OneStep().observation_size, OneStep().action_size).network

    net = spec(probe_cfg(net=dict(arch="gtrxl", gtrxl=dict(d_model=64, num_heads=8, num_layers=2))))
    g = net.net.gtrxl
    assert (g.d_model, g.num_heads, g.num_layers, net.ff_dim, net.mem_len) == (64, 8, 2, 256, 2)
    default = spec(C.preset("cpu_gtrxl"))
    assert (default.net.gtrxl.d_model, default.ff_dim, default.mem_len) == (48, 192, 8)  # paper 5.1: d = 48; ff 4 d
    assert default.image_hw is None and C.derive(C.preset("cpu_gtrxl", env={"obs": "multimodal"})).network.image_hw == (144, 256)
    assert not default.net.share_critic_cnn  # Table 2: each critic its own CNN
    shared = C.override(C.preset("cpu_gtrxl", env={"obs": "multimodal"}), ["net.share_critic_cnn=true"])
    assert C.derive(shared).network.net.share_critic_cnn
    with pytest.raises(ValueError, match="net.share_critic_cnn = true with env.obs = 'sensor'"):
        C.override(C.preset("cpu_gtrxl"), ["net.share_critic_cnn=true"])
    assert not default.net.actor_reads_critic_cnn  # Table 1: the actor trains its own CNN
    reads = C.override(shared, ["net.actor_reads_critic_cnn=true"])
    assert C.derive(reads).network.net.actor_reads_critic_cnn
    with pytest.raises(ValueError, match="net.actor_reads_critic_cnn = true with share_critic_cnn = false.*set "
                                         "share_critic_cnn = true"):
        C.override(C.preset("cpu_gtrxl", env={"obs": "multimodal"}), ["net.actor_reads_critic_cnn=true"])


def test_demonstrations_are_expert_flights_beside_an_unchanged_run(tmp_path):
    """`demos`: the expert's episodes, drawn from their own key (the run's env, networks and
    replay are those of the same run without them), reach the goal, and are drawn again
    identically."""
    scene = tmp_path / "short.toml"
    scene.write_text(SHORT_SCENE)
    small = dict(scene=str(scene), num_drones=2, total_steps=2 * 30, random_steps=8, replay_size=2 * 30,
                 iters_per_chunk=30, env=dict(max_steps=40, integrator="Euler"), net=dict(mlp_hidden=16),
                 sac=dict(batch_size=8, grad_updates_per_step=1, n_step=3))
    with_demos = T.make_train(C.preset("cpu", demos=3, **small))
    without = T.make_train(C.preset("cpu", demos=0, **small))
    key = jax.random.PRNGKey(0)
    ts, plain = with_demos.init(key), without.init(key)
    d = ts.demos
    assert plain.demos is None and d.episodes == 3
    np.testing.assert_array_equal(d.success, 1.0)  # the expert flies the short corridor
    ends = np.asarray(d.ends)
    last = np.asarray(d.data["last"])
    for e, end in enumerate(ends):
        assert not last[: end + 1, e].any() and last[end + 1:, e].all()
        # Each column starts an episode and ends it at the goal: a termination, not a truncation.
        assert np.asarray(d.data["first"])[0, e] and not np.asarray(d.data["first"])[1:, e].any()
        assert np.asarray(d.data["terminated"])[end, e] == 1.0 and np.asarray(d.data["truncated"])[end, e] == 0.0
    assert np.all(np.abs(np.asarray(d.data["action"])) <= with_demos.v_max + 1e-6)
    # Demonstrations change nothing else of the run's start.
    for name in ("env", "sac", "replay", "key", "memory"):
        same = jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), np.asarray(b)),
                                  getattr(ts, name), getattr(plain, name))
        assert all(jax.tree.leaves(same)), name
    # Drawn again at every start from the seed: a resume replays the same demonstrations.
    again = with_demos.init(key).demos
    assert all(jax.tree.leaves(jax.tree.map(np.array_equal, d, again)))
    # Training on them, chunk after chunk, is the eval.py fixture's run (tests/test_eval.py).


def test_demonstrations_need_a_corridor_env():
    with pytest.raises(ValueError, match="demos = 2: only a CorridorEnv"):
        T.make_train(probe_cfg(demos=2), env=OneStep())


def test_a_run_directory_being_trained_is_refused_to_a_second_writer(tmp_path):
    """Two processes training one run directory would interleave rows and overwrite each
    other's checkpoints: while one holds the directory's lock, another fit is refused before
    it writes anything, and the lock adds no file to the run."""
    import fcntl
    import os

    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.jsonl").write_text('{"chunk": 0}\n')
    held = os.open(run, os.O_RDONLY)  # what a running fit holds: another open file description
    fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        before = {p.name: p.read_bytes() for p in run.iterdir()}
        # The holder is named by its process id (here this one, through another descriptor).
        with pytest.raises(ValueError, match=f"{run}: process {os.getpid()} is training this run now"):
            runner.fit(probe_cfg(), run, env=OneStep())
        assert {p.name: p.read_bytes() for p in run.iterdir()} == before
    finally:
        os.close(held)
    fd = runner._lock_run_dir(run)  # free again once the holder closes it
    os.close(fd)


class FakeWandb:
    """A stand-in for the wandb module: records what a run gives it."""

    def __init__(self):
        self.inits, self.configs, self.logs, self.axes, self.finished = [], [], [], [], 0
        fake = self

        class Config:
            def update(self, values, allow_val_change=False):
                fake.configs.append((dict(values), allow_val_change))

        class Run:
            config = Config()

            def log(self, values):
                fake.logs.append(values)

            def define_metric(self, name, step_metric=None):
                fake.axes.append((name, step_metric))

            def finish(self):
                fake.finished += 1

        self.Run = Run

    def init(self, **kw):
        self.inits.append(kw)
        return self.Run()

    class Image:
        def __init__(self, data):
            self.data = np.asarray(data)


def test_tensorboard_and_wandb_get_the_config_every_curve_and_the_eval_frames(tmp_path, monkeypatch):
    """TensorBoard holds the config as hparams (and as text), every curve of curves.png the
    rows hold as scalars at the rows' env steps, and the frame each evaluation returns as an
    image; W&B, through a stand-in module, the same."""
    import sys

    import tb_events
    from jaxuav.evaluation import plots

    pytest.importorskip("tensorboardX")
    frame = np.arange(12, dtype=np.uint8).reshape(3, 4) * 20
    make_train = runner.make_train

    def with_frame(cfg, env=None, **kw):  # a probe env has no camera: its evaluation is given a frame
        tr = make_train(cfg, env, **kw)
        evaluate = tr.evaluate
        return dataclasses.replace(tr, evaluate=lambda actor, key: {**evaluate(actor, key), T.EVAL_FRAME: frame})

    monkeypatch.setattr(runner, "make_train", with_frame)
    wandb = FakeWandb()
    monkeypatch.setitem(sys.modules, "wandb", wandb)
    cfg = probe_cfg()
    run = tmp_path / "r"
    _, rows = runner.fit(cfg, run, env=OneStep(), wandb="proj")

    (hp,) = tb_events.hparams(run / "tb")
    flat = logs.flat_hparams(C.to_dict(cfg))
    assert hp == {k: float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v
                  for k, v in flat.items()}
    assert hp["net.arch"] == "mlp" and hp["sac.batch_size"] == 32.0 and hp["env.max_steps"] == 2.0
    assert tb_events.tags(run / "tb").count("config/text_summary") == 1
    scalars = tb_events.scalars(run / "tb")
    drawn = [k for k, _ in plots.CURVES if any(k in r for r in rows)]
    assert {"episode/return", "eval/return", "train/critic_loss", "train/alpha", "train/q"} <= set(drawn)
    for k in drawn:
        want = {r["env_steps"]: r[k] for r in rows if k in r}
        assert scalars[k] == pytest.approx(want, rel=1e-6), k
    evals = [r["env_steps"] for r in rows if "eval/return" in r]
    assert evals == [8 * 40 * 2, 8 * 40 * 4]
    assert tb_events.images(run / "tb")[T.EVAL_FRAME] == {s: (3, 4, 3) for s in evals}
    assert all(T.EVAL_FRAME not in r for r in rows)  # an image, not a metric

    (init,) = wandb.inits
    assert init["project"] == "proj" and init["name"] == "r" and wandb.configs == [(flat, True)]
    assert init["id"] == (run / logs.WANDB_ID_FILE).read_text().strip() and wandb.finished == 1
    logged = [v for v in wandb.logs if "episode/return" in v]
    assert [v["env_steps"] for v in logged] == [r["env_steps"] for r in rows]
    assert all(v[k] == r[k] for v, r in zip(logged, rows) for k in drawn if k in r)
    images = [v for v in wandb.logs if T.EVAL_FRAME in v]
    assert [v["env_steps"] for v in images] == evals
    np.testing.assert_array_equal(images[0][T.EVAL_FRAME].data, frame)
    assert ("train/*", "env_steps") in wandb.axes and ("eval/*", "env_steps") in wandb.axes


def test_a_resume_writes_no_second_hparams_and_logs_into_the_same_wandb_run(tmp_path, monkeypatch):
    """The second writer of a run's tb/ (its resume) adds no hparams; the resume's W&B run is
    the first one's (its id kept in the run directory), a new run's another."""
    import sys

    import tb_events

    pytest.importorskip("tensorboardX")
    for i in range(2):
        logs.close_tensorboard(logs.tensorboard(tmp_path, hparams={"seed": 3, "net.arch": "mlp"}))
        # Apart from the next writer's, which within the same second takes the same file name.
        (written,) = set((tmp_path / "tb").glob("events.out.tfevents.*")) - set((tmp_path / "tb").glob("*.run*"))
        written.rename(written.with_name(f"{written.name}.run{i}"))
    assert len(list((tmp_path / "tb").glob("events.out.tfevents.*"))) == 2
    assert tb_events.hparams(tmp_path / "tb") == [{"seed": 3.0, "net.arch": "mlp"}]
    wandb = FakeWandb()
    monkeypatch.setitem(sys.modules, "wandb", wandb)
    for resume in (False, True, False):
        logs.wandb_run(tmp_path, "proj", {}, resume)
    first, resumed, fresh = wandb.inits
    assert resumed["id"] == first["id"] != fresh["id"] and resumed["resume"] == "allow"


def test_cli_refuses_wandb_without_the_package_in_one_line(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb raises ImportError
    cli = script("train")
    assert cli.main(["--wandb", "proj", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "error: --wandb proj: the wandb package is not installed; install it with pip install 'jaxuav[wandb]'" in err
    assert not (tmp_path / "r").exists()
