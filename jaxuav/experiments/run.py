"""Running an experiment's grid: each run is `python train.py` in its own process, into
`<out>/<cell name>/`, one after another or `at_once` at a time; `run` can be stopped at any
point and started again with the same command, and it goes on where it stopped.

Each run directory gets `cell.json`: the cell, the command that trains it from scratch, and
its status, written after every attempt:
  * done: train.py exited 0 (the run completed its steps, or used its minutes);
  * failed: train.py exited with an error (its output is in the directory's train.log);
    the next `run` tries it again, from its last checkpoint when it has one;
  * interrupted: stopped by Ctrl-C; the next `run` resumes it.
With `test_episodes` in the spec, a trained run then flies its test flights (`eval.py`, the
paper's protocol from its best checkpoint, into `<run>/test/`); cell.json's `test` says
whether they are done, and a run whose flights failed or were stopped flies them again at
the next `run`, without training again.
A run with a checkpoint is resumed (`train.py --out DIR --resume`), with what is left of its
`minutes` (metrics.jsonl's `wall_s` counts across resumes); a run directory without one holds
nothing to keep, and starts again. A process per run keeps each run's memory and compile apart,
and one that crashes the interpreter fails alone.

With `seeds_in_one_program` the unit is a table row: one `train.py --seeds ...` (one jitted
program over the seeds, `runner.fit_seeds`) into `<row>/`, its log `<row>/train.log`, each
seed's run and cell.json in `<row>/s<seed>/`. The seeds start, stop and resume together, so
a row resumes when all of its seeds' last checkpoints are at the same env step, starts again
when none has one, and is refused otherwise (a seed resumed alone since, say).
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import pathlib
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from typing import Callable

from jaxuav.experiments.spec import Cell, Spec
from jaxuav.training.checkpoint import has_checkpoint, read_meta
from jaxuav.training.logs import read_metrics

TRAIN = pathlib.Path(__file__).resolve().parents[2] / "train.py"
EVAL = TRAIN.with_name("eval.py")
STATUS = "cell.json"
INTERRUPTED = 130  # train.py's exit status after Ctrl-C
# ... or a child's that Ctrl-C stopped before train.py took over its handling (importing jax)
STOPPED = (INTERRUPTED, -signal.SIGINT)


def command(spec: Spec, cell: Cell, out: pathlib.Path) -> str:
    """The shell command that trains `cell` from scratch (with seeds_in_one_program, its row's
    seeds with it), as the tables list it."""
    if spec.seeds_in_one_program:
        return shlex.join(["python", "train.py", *spec.row_args(spec.row_of(cell), out / cell.row_name)])
    return shlex.join(["python", "train.py", *spec.train_args(cell, spec.run_dir(cell, out))])


def test_command(spec: Spec, cell: Cell, out: pathlib.Path) -> str:
    """The shell command that flies `cell`'s test flights."""
    return shlex.join(["python", "eval.py", *spec.test_args(spec.run_dir(cell, out))])


def read_status(run_dir: pathlib.Path) -> dict:
    """The run's cell.json ({} when it has none)."""
    try:
        return json.loads((run_dir / STATUS).read_text())
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as e:
        raise ValueError(f"{run_dir / STATUS}: unreadable ({e}); delete it to run the cell again") from None


def flown(spec: Spec, record: dict) -> bool:
    """Whether a trained run's cell.json `record` has its test flights flown as `spec` asks
    (as many episodes: a changed `test_episodes` flies them again); True for a spec without."""
    return not spec.test_episodes or (record.get("test") == "done" and record.get("test_episodes") == spec.test_episodes)


def attempt_args(spec: Spec, cell: Cell, run_dir: pathlib.Path) -> list[str] | None:
    """train.py's arguments for the next attempt at `cell`: from scratch, a resume from its
    last checkpoint with what is left of its minutes, or None when its minutes are used."""
    if not has_checkpoint(run_dir):
        return spec.train_args(cell, run_dir)
    return _resumed(spec, ["--out", str(run_dir), "--resume", "--no-progress"], run_dir)


def row_attempt_args(spec: Spec, cells: list[Cell], out: pathlib.Path) -> list[str] | None:
    """`attempt_args` for a row of seeds in one program (seeds_in_one_program), trained into
    `out`/<row name>: from scratch when no seed has a checkpoint, a resume of them all when
    each has one at the same env step; ValueError, naming them, when they differ."""
    home, dirs = out / cells[0].row_name, [spec.run_dir(c, out) for c in cells]
    steps = [int(read_meta(d, "last")["env_steps"]) if has_checkpoint(d) else None for d in dirs]
    if all(s is None for s in steps):
        return spec.row_args(cells, home)
    if None in steps or len(set(steps)) > 1:
        at = ", ".join(f"{d.name}: {'none' if s is None else f'{s:,} env steps'}" for d, s in zip(dirs, steps))
        raise ValueError(f"{home}: its seeds' last checkpoints differ ({at}), so they cannot resume as one program; "
                         f"delete {home} to train the row again (a seed with a checkpoint trains on alone with "
                         "python train.py --out DIR --resume)")
    seeds = [str(c.seed) for c in cells]
    return _resumed(spec, ["--seeds", *seeds, "--out", str(home), "--resume", "--no-progress"], dirs[0])


def _resumed(spec: Spec, args: list[str], run_dir: pathlib.Path) -> list[str] | None:
    """A resume's `args` with what is left of the spec's minutes, by `run_dir`'s clock (a row's
    seeds share one); None when they are used."""
    if spec.minutes is None:
        return args
    # The clock stands where the resume starts again: at its checkpoint's row, not at a
    # later row whose chunk a crash lost and the resume flies again.
    at = int(read_meta(run_dir, "last")["env_steps"])
    rows = [r for r in read_metrics(run_dir / "metrics.jsonl") if r["env_steps"] <= at]
    left = spec.minutes - (rows[-1]["wall_s"] / 60.0 if rows else 0.0)
    if left <= 0.0:
        return None
    return args + ["--minutes", f"{left:.4g}"]


def _launch(args: list[str], log: pathlib.Path, env: dict[str, str], script: pathlib.Path = TRAIN) -> int:
    with open(log, "a") as f:
        f.write(f"$ python {script.name} {shlex.join(args)}\n")
        f.flush()
        return subprocess.call([sys.executable, str(script), *args], stdout=f, stderr=subprocess.STDOUT,
                               env={**os.environ, **env})


def child_env(at_once: int) -> dict[str, str]:
    """What each train.py process gets besides this one's environment: with `at_once` runs on
    one device, a share of its memory each (JAX's client takes 75% of an accelerator's memory
    by default, which leaves no room for a second process), unless the user set one."""
    if at_once <= 1 or "XLA_PYTHON_CLIENT_MEM_FRACTION" in os.environ:
        return {}
    return {"XLA_PYTHON_CLIENT_MEM_FRACTION": f"{0.9 / at_once:.3f}"}


def run(spec: Spec, out, launch: Callable[..., int] = _launch,
        say: Callable[[str], None] = print, at_once: int = 1) -> dict[str, str]:
    """Train every cell of `spec` not yet done into `out`; {cell name: status}.

    `launch(args, log_path, env, script=TRAIN) -> exit status` runs one train.py (a process
    by default, with `env` added to its environment), or with `script=EVAL` one eval.py.
    `at_once` runs train up to that many at a time, in the spec's order: small programs leave most of an accelerator idle, so several of them
    finish sooner together than one after another, while each one's wall-clock is then a
    shared device's (cell.json records `runs_at_once`). No new run starts after one is
    interrupted (the user's Ctrl-C, which reaches the children too)."""
    if at_once < 1:
        raise ValueError(f"--at-once {at_once}: expected >= 1")
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cells = spec.cells()
    other = next((d for c in cells for d in (out / c.name, out / c.row_name / f"s{c.seed}")
                  if d != spec.run_dir(c, out) and d.is_dir()), None)
    if other is not None:
        raise ValueError(f"{other}: a run of this grid trained with seeds_in_one_program = "
                         f"{str(not spec.seeds_in_one_program).lower()}, so its runs are laid out otherwise; "
                         f"give another --out (or set it back)")
    statuses: dict[str, str] = {}
    stop = threading.Event()
    env = child_env(at_once)

    together = spec.seeds_in_one_program
    units = spec.rows() if together else [[c] for c in cells]

    def one(i: int, unit: list[Cell]) -> None:
        try:
            attempt(i, unit)
        except Exception as e:  # this run's files: it fails alone, the grid goes on
            for cell in unit:
                statuses[cell.name] = "failed"
            say(f"  {unit[0].row_name if together else unit[0].name}: failed: {e}")

    def attempt(i: int, unit: list[Cell]) -> None:
        dirs = [spec.run_dir(c, out) for c in unit]
        records = [read_status(d) for d in dirs]
        if all(r.get("status") == "done" for r in records):
            for cell, d, r in zip(unit, dirs, records):
                statuses[cell.name] = test(cell, d, r)
            return
        if stop.is_set():
            return
        home = out / unit[0].row_name if together else dirs[0]  # train.py's --out, and its train.log
        name = f"{unit[0].row_name} (seeds {', '.join(str(c.seed) for c in unit)})" if together else unit[0].name
        if not any(has_checkpoint(d) for d in dirs) and any(d.exists() for d in dirs):
            # Started but never checkpointed: nothing in it to resume. Its log says why it
            # stopped, so it is kept beside the new one.
            old = (home / "train.log").read_text() if (home / "train.log").exists() else ""
            for d in dirs:
                if d.exists():
                    shutil.rmtree(d)
            home.mkdir(parents=True, exist_ok=True)
            if old:
                (home / "train.log.1").write_text(old)
                (home / "train.log").unlink(missing_ok=True)
        for d in dirs:
            d.mkdir(parents=True, exist_ok=True)
        args = row_attempt_args(spec, unit, out) if together else attempt_args(spec, unit[0], home)
        attempts = max(r.get("attempts", 0) for r in records)
        if args is None:
            rc, wall = 0, records[0].get("last_attempt_s", 0.0)
            say(f"[{i + 1}/{len(units)}] {name}: its {spec.minutes:g} minutes are used")
        else:
            say(f"[{i + 1}/{len(units)}] {name}: " + ("resuming" if "--resume" in args else "training"))
            t0 = time.perf_counter()
            rc = launch(args, home / "train.log", env)
            wall = time.perf_counter() - t0
            attempts += 1
        state = "done" if rc == 0 else "interrupted" if rc in STOPPED else "failed"
        if state != "done":
            say(f"  {name}: {state} (exit status {rc}); its output is in {home / 'train.log'}")
        if state == "interrupted":
            stop.set()
        written = []
        for cell, d in zip(unit, dirs):  # every seed's status before any test flight
            record = {"cell": {"algorithm": cell.algorithm, **({"variant": cell.variant} if cell.variant else {}),
                               "scene": cell.scene, "obs": cell.obs, "seed": cell.seed},
                      "command": command(spec, cell, out), "status": state, "exit_status": rc, "attempts": attempts,
                      "last_attempt_s": round(wall, 1), "runs_at_once": at_once,
                      **({"seeds_in_one_program": [c.seed for c in unit]} if together else {})}
            (d / STATUS).write_text(json.dumps(record, indent=1) + "\n")
            statuses[cell.name] = state
            written.append(record)
        if state == "done":
            for cell, d, record in zip(unit, dirs, written):
                statuses[cell.name] = test(cell, d, record)

    def test(cell: Cell, d: pathlib.Path, record: dict) -> str:
        """Fly the trained run's test flights unless the spec has none or they are flown (as
        many episodes as the spec asks: a changed `test_episodes` flies them again); the
        cell's status: done once they are."""
        if flown(spec, record):
            return "done"
        if stop.is_set():
            return "interrupted"
        say(f"  {cell.name}: test flights")
        rc = launch(spec.test_args(d), d / "test.log", env, script=EVAL)
        state = "done" if rc == 0 else "interrupted" if rc in STOPPED else "failed"
        record = {**record, "test": state, "test_episodes": spec.test_episodes,
                  "test_command": test_command(spec, cell, out), "test_exit_status": rc}
        (d / STATUS).write_text(json.dumps(record, indent=1) + "\n")
        if state != "done":
            say(f"  {cell.name}: test flights {state} (exit status {rc}); their output is in {d / 'test.log'}")
        if state == "interrupted":
            stop.set()
        return state

    with concurrent.futures.ThreadPoolExecutor(max_workers=at_once) as pool:
        futures = [pool.submit(one, i, unit) for i, unit in enumerate(units)]
        try:
            for f in futures:
                f.result()
        except BaseException:
            # Ctrl-C (which the children got too): the runs not yet started must not start.
            stop.set()
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return {c.name: statuses[c.name] for c in cells if c.name in statuses}
