"""Orbax checkpoints of the whole training state, with the config beside it.

A run directory holds:

    config.json            the TrainConfig (also inside every checkpoint's metadata)
    checkpoints/last/N/    the last `keep` checkpoints (N = env steps)
    checkpoints/best/N/    the one with the best evaluation success so far

Each checkpoint has three items: `state` (SAC parameters, targets, alpha, optimiser states,
the batched environment state, the actor's memory, DAgger's plans where the run has them, the
RNG key, counters, and the replay if asked), `meta` (JSON: config, chunk, env steps, eval
metrics, whether the replay is in, and `policy`, what the actor reads and emits:
`policy_meta`) and `policy` (the actor's parameters alone, nested as flax holds them under
`actor`: `policy_tree`), which plain orbax reads

    ocp.StandardCheckpointer().restore(step_dir / "policy")["actor"]["params"]["head"]["kernel"]

and `evaluation.restore.load_policy` restores without reading the training state. The three
are written together and renamed into place at once, so a step directory holds all or none.
Checkpoints written before the `policy` item hold the same parameters at `['sac'].actor` of
`state` (`restore_part`). Restoring is always against an abstract target built from the saved
config, so a structure, shape or dtype mismatch fails loudly instead of half-restoring, and
any failure reaches the user as a `CheckpointError` naming the path.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import hashlib
import json
import logging
import math
import os
import pathlib
import re
import shutil
import threading
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from jaxuav.orbax_logs import failed_reads_muted, quiet_read_only
from jaxuav.training import config as C

FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt or does not match the code/config restoring it."""


AUTO_REPLAY_BYTES = 64 * 2**20


def replay_bytes(ts) -> int:
    """Bytes of a TrainState's replay (concrete or from `jax.eval_shape`)."""
    return sum(math.prod(x.shape) * jnp.dtype(x.dtype).itemsize for x in jax.tree.leaves(getattr(ts, "replay", None)))


def includes_replay(cfg, ts) -> bool:
    """Whether this run's checkpoints hold its replay: `cfg.checkpoint_replay` when set, else
    (None) when the replay is at most AUTO_REPLAY_BYTES. A small replay (the cpu preset's,
    2.5 MiB) makes a resume exact; a larger one (the gpu preset's 2M sensor steps, 126 MiB;
    images: 1.4 GiB in the cpu preset, 10.3 GiB in gpu_images) would be written again at
    every evaluation, so there a resumed run starts with an empty replay. A state with no
    replay (PPO's) holds none."""
    if not hasattr(ts, "replay"):
        return False
    if cfg.checkpoint_replay is not None:
        return bool(cfg.checkpoint_replay)
    return replay_bytes(ts) <= AUTO_REPLAY_BYTES


def state_tree(ts, include_replay: bool) -> dict:
    """The saved pytree of a TrainState: the learner's state under its `AGENT` key ('sac',
    or 'ppo' for `ppo_program.PPOTrainState`, which has no replay and is saved whole)."""
    if not hasattr(ts, "replay"):
        return {f.name: getattr(ts, f.name) for f in dataclasses.fields(ts)}
    tree = {ts.AGENT: getattr(ts, ts.AGENT), "env": ts.env, "memory": ts.memory, "key": ts.key,
            "iteration": ts.iteration, "env_steps": ts.env_steps}
    if ts.teacher is not None:
        # DAgger's plans (training/dagger.py), of the layouts the saved env states fly: only a
        # run with DAgger has them, and with them its resume labels as the run would have.
        tree["teacher"] = ts.teacher
    if include_replay:
        tree["replay"] = ts.replay
    return tree


POLICY = "policy"  # the item holding the actor's parameters alone
POLICY_FORMAT = 1  # of `policy_meta`'s record


def policy_tree(ts) -> dict:
    """The `policy` item of a TrainState: `{'actor': the actor's parameters}`, nested."""
    return {"actor": ts.actor}


def actor_path(cfg) -> str:
    """The actor's key path in a checkpoint's saved state (`state_tree`): `['sac'].actor`, or
    `['ppo'].actor` for a PPO run."""
    return f"['{cfg.algo}'].actor"


UNIT_ACTIONS = "[-1, 1], times v_max m/s"  # the units of `EnvConfig.unit_actions`' actions


def policy_meta(obs, action_size: int, v_max: float, state_scaling=None, decision_dt: float | None = None,
                units: str = "m/s") -> dict:
    """What the `policy` item's actor reads and emits, as JSON for the checkpoint's metadata:
    the observation of one drone (`obs`: a dict of arrays or their shapes, e.g. `{'state':
    f32[10]}`), the action's size and bound `v_max` (what the actor's tanh scales to: the
    env's `action_limit`, m/s, or 1 with `units` UNIT_ACTIONS), the env's scaling of the
    state (`CorridorEnv.state_scaling`: (offset, scale) of its leading entries, or None) and
    the seconds between decisions."""
    out = {"format": POLICY_FORMAT,
           "observation": {k: {"shape": [int(n) for n in x.shape], "dtype": str(jnp.dtype(x.dtype))}
                           for k, x in sorted(obs.items())},
           "action": {"shape": [int(action_size)], "units": units, "low": -float(v_max), "high": float(v_max)},
           "v_max": float(v_max), "decision_dt": None if decision_dt is None else float(decision_dt),
           "state_scaling": None}
    if state_scaling is not None:
        offset, scale = (np.asarray(a).tolist() for a in state_scaling)
        out["state_scaling"] = {"offset": offset, "scale": scale}
    return out


def policy_observation(record: dict) -> dict:
    """One drone's observation as `policy_meta` recorded it: {name: jax.ShapeDtypeStruct}."""
    return {k: jax.ShapeDtypeStruct(tuple(int(n) for n in x["shape"]), jnp.dtype(x["dtype"]))
            for k, x in record["observation"].items()}


def abstract_target(cfg, ts) -> dict:
    """The shapes and dtypes that `restore` fills for this run: `state_tree` of a TrainState,
    concrete or from `jax.eval_shape`, with the replay where `includes_replay` says. A
    concrete state's shardings come along, so the state is restored straight onto its devices
    whatever device count wrote it (orbax reads each device's part of every array)."""
    shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None)), ts)
    return state_tree(shapes, includes_replay(cfg, shapes))


def _pack(tree) -> dict:
    """A flat {key path: array} of the non-empty leaves (orbax cannot store zero-size
    arrays, which mjx.Data has for absent actuators and contacts)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(p): x for p, x in flat if x.size > 0}


def _unpack(abstract, packed: dict):
    flat, treedef = jax.tree_util.tree_flatten_with_path(abstract)
    leaves = []
    for p, x in flat:
        k = jax.tree_util.keystr(p)
        leaves.append(packed[k] if x.size > 0 else jnp.zeros(x.shape, x.dtype))
    return jax.tree_util.tree_unflatten(treedef, leaves)


def eval_score(e: dict, on: str = "scene") -> tuple[float, float]:
    """The best checkpoint's order: eval success rate first; obstacles passed only between equal
    rates (a weighted sum would let more obstacles outrank more successes). `on` (config
    `best_on`): the training scene's evaluation, or the mean over `eval_scenes` (their success
    rate, then the share of each one's obstacles passed)."""
    if on == "eval_scenes":
        return float(e.get("eval_scenes/success_rate", 0.0)), float(e.get("eval_scenes/obstacles_passed_share", 0.0))
    return float(e.get("eval/success_rate", 0.0)), float(e.get("eval/obstacles_passed", 0.0))


ITEMS = ("state", "meta", POLICY)  # a step directory's items
# One checkpoint write at a time in the process, whichever run it is of: orbax's save of the
# same step by two managers at once (seeds trained together, `runner.fit_seeds`) collided in
# its temporary directories ("Directory not empty" on the rename).
_WRITING = threading.Lock()


class Checkpointer:
    """Keeps the last `keep` checkpoints and the best by eval success (`eval_score` on
    `best_on`).

    `save` returns once the state is copied; a background thread writes it (orbax's own
    asynchronous save still spends 0.2-1 s of the caller's time a checkpoint on a 2-core CPU
    in directory and metadata work, and a tie with the best writes two). One write is in
    flight at a time: the next `save` waits for it. A write's error reaches the caller at the
    next `save`, `wait` or `close`, so a failed write stops the run with the checkpoints
    written before it kept. Writes of several Checkpointers in one process take turns."""

    def __init__(self, run_dir, keep: int = 3, best_on: str = "scene"):
        check_finished(run_dir)
        self._writer = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="jaxuav-checkpoint")
        self._pending: concurrent.futures.Future | None = None
        self._failed = False
        root = pathlib.Path(run_dir).absolute() / "checkpoints"
        self._root = root
        opts = dict(enable_async_checkpointing=True, create=True)
        if jax.process_count() > 1:
            # One process writes the run's checkpoints, from host copies of the whole state
            # (`sharding.host_copy`): orbax then waits for no other process.
            me = jax.process_index()
            opts["multiprocessing_options"] = ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me})
        self.last = ocp.CheckpointManager(root / "last", options=ocp.CheckpointManagerOptions(max_to_keep=keep, **opts),
                                          item_names=ITEMS)
        self.best = ocp.CheckpointManager(root / "best", options=ocp.CheckpointManagerOptions(max_to_keep=1, **opts),
                                          item_names=ITEMS)
        steps = self.best.all_steps()
        self.best_score: tuple[float, float] | None = None
        if steps:
            step_dir = root / "best" / str(steps[-1])
            aside = f"; move {step_dir} aside to go on (the last checkpoints are not affected)"
            try:
                e = _meta_at(step_dir).get("eval")
                # The best's rank comes from its evaluation, not a stored number, so runs saved
                # under an earlier scoring rule rank by this one too.
                self.best_score = eval_score(e, best_on)
            except CheckpointError as err:
                self.close()
                raise CheckpointError(f"{err}{aside}") from None
            except (AttributeError, TypeError, ValueError):
                self.close()
                raise CheckpointError(f"{step_dir / 'meta' / 'metadata'}: field 'eval': expected the evaluation's "
                                      f"metrics (eval/success_rate, eval/obstacles_passed), got {e!r}{aside}") from None

    def beats_best(self, score: tuple[float, float] | None) -> bool:
        """Whether a checkpoint of this score (`eval_score`) would be saved to `best`. Ties go
        to the later checkpoint: the same score after more training."""
        return score is not None and (self.best_score is None or tuple(score) >= self.best_score)

    def save(self, step: int, tree: dict, meta: dict, score: tuple[float, float] | None = None,
             policy: dict | None = None) -> bool:
        """Save to `last`; also to `best` when `score` (`eval_score`) beats the best so far.
        Returns is-best. `policy` (`policy_tree`) is written as the `policy` item, in the same
        step directory and rename as the state. The arrays are copied to host memory before
        this returns (the next chunk donates the device buffers they came from; a device-side
        copy would compile a program per leaf shape) and written in the background."""
        self._finish_pending()
        meta = {**meta, "format_version": FORMAT_VERSION, "score": None if score is None else list(score)}
        tree = {k: np.array(x) for k, x in _pack(tree).items()}
        if policy is not None:
            policy = jax.tree.map(np.array, policy)
        is_best = self.beats_best(score)
        if is_best:
            self.best_score = tuple(score)
        self._pending = self._writer.submit(self._write, step, tree, meta, is_best, policy)
        return is_best

    def _write(self, step: int, tree: dict, meta: dict, is_best: bool, policy: dict | None):
        with _WRITING, _failed_saves_muted() as muted:
            try:
                self._write_both(step, tree, meta, is_best, policy)
                return
            except Exception as e:  # orbax and TensorStore raise many types; all mean "not written"
                failure = e
                muted.drain()
        self._failed = True
        where = _discard(self._root, step)
        raise CheckpointError(f"cannot write checkpoint {where}: {os_reason(failure)}; "
                              f"{kept_line(self._root.parent)}") from None

    def _write_both(self, step: int, tree: dict, meta: dict, is_best: bool, policy: dict | None):
        items = dict(state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta))
        if policy is not None:
            items[POLICY] = ocp.args.StandardSave(policy)
        args = ocp.args.Composite(**items)
        self.last.save(step, args=args, force=True)
        if is_best:
            self.best.wait_until_finished()
            # A run resumed from an older `last` (the newest one moved aside) can reach the
            # step of the best again, or beat a best saved at a later step: the new one replaces it.
            for old in self.best.all_steps():
                if old >= step:
                    self.best.delete(old)
            self.best.save(step, args=args, force=True)
        self.last.wait_until_finished()
        self.best.wait_until_finished()
        write_checksums(self._root / "last" / str(step))
        if is_best:
            write_checksums(self._root / "best" / str(step))

    def _finish_pending(self):
        pending, self._pending = self._pending, None
        if pending is not None:
            pending.result()

    def wait(self):
        self._finish_pending()
        if not self._failed:  # orbax would raise the failed write's error again
            self.last.wait_until_finished()
            self.best.wait_until_finished()

    def close(self):
        try:
            self.wait()
        finally:
            self._writer.shutdown(wait=True)
            with _failed_saves_muted():
                try:
                    self.last.close()
                    self.best.close()
                except Exception:
                    if not self._failed:  # else orbax raises the failed write's error again: reported once
                        raise


def os_reason(e: BaseException) -> str:
    """Why a write failed, as the OS says it ("No space left on device"): an OSError's own
    text, found in the chain of causes, or the error code TensorStore writes into its message
    (`[os_error_code='28']`); else the error's first words."""
    seen = e
    while seen is not None:
        if isinstance(seen, OSError) and seen.strerror:
            return seen.strerror
        code = re.search(r"os_error_code='(\d+)'", str(seen))
        if code:
            return os.strerror(int(code.group(1)))
        seen = seen.__cause__ or seen.__context__
    return _first_words(e)


def kept_line(run_dir) -> str:
    """What a run that stops on a failed write keeps: its newest finished checkpoint, by path."""
    last = pathlib.Path(run_dir).absolute() / "checkpoints" / "last"
    steps = checkpoint_steps(last)
    if not steps:
        return "no checkpoint was written before it"
    return f"the last good checkpoint {last / str(steps[-1])} is kept"


def _discard(root: pathlib.Path, step: int) -> pathlib.Path:
    """Remove what a failed save of `step` left under the managers' directories (orbax's
    `<step>.orbax-checkpoint-tmp*` directories, which it never removes, and a step directory
    it finished without the checksums a whole checkpoint has), so that only whole checkpoints
    remain. Returns the step directory whose save failed: `best`'s when `last`'s finished."""
    finished = {name: step in checkpoint_steps(root / name) for name in ("last", "best")}
    for name in ("last", "best"):
        d = root / name
        for leftover in d.glob(f"{step}.orbax-checkpoint-tmp*"):
            shutil.rmtree(leftover, ignore_errors=True)
        done = d / str(step)
        if done.is_dir() and not (done / CHECKSUMS).exists():
            shutil.rmtree(done, ignore_errors=True)
    return root / ("best" if finished["last"] and not finished["best"] else "last") / str(step)


@contextlib.contextmanager
def _failed_saves_muted():
    """A failed save's other reports kept from the user, who gets one line from `_write`:
    orbax logs the failure at ERROR from each of its threads, and TensorStore's writes still
    in flight print their tracebacks ("Event loop is closed") as for a failed read."""

    def keep(record):
        return not (record.levelno >= logging.ERROR and "orbax" in record.pathname)

    log = logging.getLogger("absl")
    log.addFilter(keep)
    try:
        with failed_reads_muted() as muted:
            yield muted
    finally:
        log.removeFilter(keep)


def resolve(path, which: str = "best") -> tuple[pathlib.Path, int]:
    """(manager directory, step) for a run dir, a `checkpoints/last|best` dir, or a step dir."""
    p = pathlib.Path(path).absolute()
    if not p.exists():
        raise CheckpointError(f"{path}: no such checkpoint or run directory")
    if (p / "checkpoints").is_dir():
        p = p / "checkpoints"
    if (p / "last").is_dir() or (p / "best").is_dir():
        order = [which, "last"] if which != "last" else ["last"]
        for name in order:
            d = p / name
            steps = checkpoint_steps(d)
            if steps:
                return d, steps[-1]
        raise CheckpointError(f"{path}: the run directory holds no finished checkpoint")
    if p.name.isdigit() and (p / "meta").exists():
        return p.parent, int(p.name)
    steps = checkpoint_steps(p)
    if steps:
        return p, steps[-1]
    if p.name.isdigit() and p.parent.name in ("last", "best"):
        raise CheckpointError(f"{path}: an unfinished checkpoint (no 'meta'): nothing to restore")
    if p.name in ("last", "best") and p.parent.name == "checkpoints":
        raise CheckpointError(f"{path}: holds no finished checkpoint")
    raise CheckpointError(f"{path}: not a jaxuav checkpoint (expected a run dir, checkpoints/last|best, or a step dir)")


CHECKSUMS = "checksums.json"


def _digests(step_dir: pathlib.Path, items: tuple[str, ...] | None = None) -> dict[str, str]:
    """SHA-256 of every file of a step directory but the checksum file, by relative path (with
    `items`, of the files in those items' directories alone)."""
    out = {}
    files = step_dir.rglob("*") if items is None else (f for i in items for f in (step_dir / i).rglob("*"))
    for f in sorted(files):
        if f.is_file() and f.name != CHECKSUMS:
            h = hashlib.sha256()
            with f.open("rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
            out[str(f.relative_to(step_dir))] = h.hexdigest()
    return out


def write_checksums(step_dir: pathlib.Path) -> None:
    """Record the digests of a finished step directory (`checksums.json`, written whole or not
    at all), so that a file changed or damaged afterwards is refused by `verify`."""
    step_dir = pathlib.Path(step_dir)
    tmp = step_dir / (CHECKSUMS + ".tmp")
    tmp.write_text(json.dumps({"sha256": _digests(step_dir)}, indent=1, sort_keys=True))
    tmp.replace(step_dir / CHECKSUMS)


def verify(step_dir: pathlib.Path, items: tuple[str, ...] | None = None) -> None:
    """CheckpointError naming the first file of `step_dir` that is missing or differs from its
    recorded digest; with `items` (e.g. `("meta", "policy")`), of those items' files alone, so
    that reading the policy does not hash the training state. A checkpoint written before
    checksums were recorded (no checksums.json) passes; files the record does not name are not
    checked."""
    step_dir = pathlib.Path(step_dir)
    file = step_dir / CHECKSUMS
    if not file.exists():
        return
    try:
        want = json.loads(file.read_text())["sha256"]
        if not isinstance(want, dict):
            raise TypeError(type(want).__name__)
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{file}: checkpoint is corrupt: unreadable checksums ({e})") from None
    have = _digests(step_dir, items)
    if items is not None:
        want = {rel: d for rel, d in want.items() if pathlib.PurePath(rel).parts[0] in items}
    for rel, digest in sorted(want.items()):
        if rel not in have:
            raise CheckpointError(f"{step_dir}: checkpoint is corrupt: {rel} is missing")
        if have[rel] != digest:
            raise CheckpointError(f"{step_dir}: checkpoint is corrupt: {rel} differs from the checksum "
                                  "recorded when it was written")


def has_checkpoint(run_dir) -> bool:
    """Whether `run_dir` holds at least one finished checkpoint."""
    root = pathlib.Path(run_dir) / "checkpoints"
    return bool(checkpoint_steps(root / "last") or checkpoint_steps(root / "best"))


def _unfinished(d: pathlib.Path) -> list[pathlib.Path]:
    """Step directories of a manager directory that hold no finished checkpoint (no `meta`
    or `state`): orbax writes a step elsewhere and renames it when done, so one of these was
    left by hand or a copy cut short, and orbax refuses to save that step again."""
    if not d.is_dir():
        return []
    done = set(checkpoint_steps(d))
    return sorted((c for c in d.iterdir() if c.name.isdigit() and c.is_dir() and int(c.name) not in done),
                  key=lambda c: int(c.name))


def check_finished(run_dir):
    """CheckpointError naming the first unfinished step directory of the run's checkpoints,
    before a run or resume writes anything (saving that step would fail only after training
    up to it)."""
    root = pathlib.Path(run_dir).absolute() / "checkpoints"
    for name in ("last", "best"):
        bad = _unfinished(root / name)
        if bad:
            missing = " and ".join(f"'{f}'" for f in ("meta", "state") if not (bad[0] / f).exists())
            raise CheckpointError(f"{bad[0]}: an unfinished checkpoint (no {missing}), which would block saving "
                                  f"step {bad[0].name}; move it aside or delete it to go on")


def checkpoint_steps(d) -> list[int]:
    """The steps of a manager directory's finished checkpoints (`checkpoints/last`), ascending."""
    d = pathlib.Path(d)
    if not d.is_dir():
        return []
    return sorted(int(c.name) for c in d.iterdir() if c.name.isdigit() and (c / "meta").exists() and (c / "state").exists())


def _meta_at(step_dir: pathlib.Path) -> dict:
    """The JSON metadata of one step directory, or CheckpointError naming it."""
    file = step_dir / "meta" / "metadata"
    try:
        meta = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{file}: unreadable checkpoint metadata ({e})") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{file}: checkpoint metadata is a JSON {type(meta).__name__}, not an object")
    return meta


def read_meta(path, which: str = "best") -> dict:
    """The metadata (config, score, counters) of the checkpoint `resolve` picks."""
    d, step = resolve(path, which)
    return _meta_at(d / str(step))


def read_config(path, which: str = "best"):
    """The TrainConfig saved in a checkpoint's metadata (with its metadata), or CheckpointError.
    A config written before the config tree is migrated (`config.migrate`)."""
    d, step = resolve(path, which)
    meta = _meta_at(d / str(step))
    file = d / str(step) / "meta" / "metadata"
    for key in ("config", "env_steps", "chunk"):
        if key not in meta:
            raise CheckpointError(f"{file}: field {key!r} is missing")
    for key, what in (("env_steps", "a count of env steps"), ("chunk", "a chunk index")):
        if not isinstance(meta[key], int) or isinstance(meta[key], bool) or meta[key] < 0:
            raise CheckpointError(f"{file}: field {key!r} = {meta[key]!r}: expected {what}")
    try:
        return C.from_dict(meta["config"]), meta
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{file}: field 'config' holds no usable config ({e})") from None


def _checked_meta(where: pathlib.Path) -> dict:
    meta = _meta_at(where)
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{where}: checkpoint format {meta.get('format_version')} is not {FORMAT_VERSION}")
    return meta


def _read_state(d: pathlib.Path, step: int, target: dict, state_args) -> dict:
    """The `state` item of step `step` under manager directory `d`, read with `state_args`
    and checked against the packed `target`; any failure as a CheckpointError naming it."""
    where = d / str(step)
    with quiet_read_only():
        mgr = ocp.CheckpointManager(d, item_names=("state", "meta"), options=ocp.CheckpointManagerOptions(read_only=True))
    failure = None
    with failed_reads_muted() as muted:
        try:
            out = mgr.restore(step, args=ocp.args.Composite(state=state_args))
        except Exception as e:  # orbax raises many types; all of them mean "this checkpoint cannot be used"
            failure = _first_words(e)
        finally:
            mgr.close()
        if failure is not None:
            muted.drain()
    if failure is not None:
        raise CheckpointError(f"{where}: checkpoint is corrupt or does not match this config/code: {failure}")
    _check_same(target, out["state"], where)
    return out["state"]


# Leaves of the saved state that runs of earlier versions did not have, each with the value
# such a run had in effect (a counter of an ending it could not yet tell apart; every
# obstacle in the corridor, before pools could park some): a checkpoint without them
# restores with these, so an older run evaluates and resumes. Any other leaf a checkpoint
# lacks is a mismatch.
ADDED_LEAVES = {
    "['env'].info['episode'].non_finite": 0.0,
    "['env'].metrics['episode/non_finite']": 0.0,
    "['env'].info['layout'].obstacle_present": True,
}


def _saved_keys(step_dir: pathlib.Path) -> set[str] | None:
    """The key paths the `state` item of a step directory holds, or None where its metadata
    cannot be read (the restore then reports why)."""
    try:
        with quiet_read_only():
            return set(ocp.PyTreeCheckpointer().metadata(step_dir / "state").item_metadata.keys())
    except Exception:  # orbax raises many types; the restore that follows names the fault
        return None


def _partial_args(target: dict):
    """Restore arguments that read `target`'s keys of a checkpoint holding more."""
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = {k: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None) or device)
              for k, x in target.items()}
    return ocp.args.PyTreeRestore(target, restore_args=ocp.checkpoint_utils.construct_restore_args(target),
                                  partial_restore=True)


def restore(path, abstract_tree: dict, which: str = "best") -> tuple[dict, dict]:
    """Restore `(state tree, meta)` against `abstract_tree` (e.g. from `jax.eval_shape`); the
    `ADDED_LEAVES` a checkpoint of an earlier version lacks take their values."""
    d, step = resolve(path, which)
    verify(d / str(step))
    meta = _checked_meta(d / str(step))
    target = jax.tree.map(ocp.utils.to_shape_dtype_struct, _pack(abstract_tree))
    saved = _saved_keys(d / str(step))
    added = sorted(k for k in target if k in ADDED_LEAVES and saved is not None and k not in saved)
    if added:
        present = {k: x for k, x in target.items() if k not in added}
        state = _read_state(d, step, present, _partial_args(present))
        state.update({k: jnp.full(target[k].shape, ADDED_LEAVES[k], target[k].dtype) for k in added})
    else:
        state = _read_state(d, step, target, ocp.args.StandardRestore(target))
    return _unpack(abstract_tree, state), meta


def restore_part(path, prefix: str, abstract, which: str = "best") -> tuple[Any, dict]:
    """One subtree of a checkpoint's state, without reading the rest: `prefix` is its key path
    in the saved tree (`"['sac'].actor"` for the actor's parameters), `abstract` its shapes.
    A policy restored this way needs no trainer, replay or environment state."""
    d, step = resolve(path, which)
    verify(d / str(step))
    meta = _checked_meta(d / str(step))
    target = {prefix + k: x for k, x in _pack(abstract).items()}
    state = _read_state(d, step, target, _partial_args(target))
    return _unpack(abstract, {k[len(prefix):]: v for k, v in state.items()}), meta


def policy_record(step_dir) -> dict | None:
    """The metadata's `policy_meta` record of a step directory that holds the `policy` item;
    None for a checkpoint written before it (which holds neither). CheckpointError naming a
    record this version cannot read."""
    step_dir = pathlib.Path(step_dir)
    meta = _meta_at(step_dir)
    if not (step_dir / POLICY).is_dir() or "policy" not in meta:
        return None
    record, file = meta["policy"], step_dir / "meta" / "metadata"
    try:
        if record["format"] != POLICY_FORMAT:
            raise CheckpointError(f"{file}: field 'policy.format' = {record['format']!r}: this version reads "
                                  f"format {POLICY_FORMAT}")
        policy_observation(record)
        float(record["v_max"]), int(record["action"]["shape"][0])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{file}: field 'policy' holds no usable policy record ({type(e).__name__}: {e})") from None
    return record


def restore_policy(step_dir) -> Any:
    """The actor's parameters from a step directory's `policy` item, nested as saved (host
    arrays), reading and hashing nothing of the training state. Their shapes are checked
    where the networks read them (`evaluation.restore.load_policy`'s step): tracing the
    actor's init for them would take longer than the restore itself (0.5-1.4 s on a CPU)."""
    step_dir = pathlib.Path(step_dir)
    verify(step_dir, ("meta", POLICY))
    _checked_meta(step_dir)
    where = step_dir / POLICY
    failure = None
    with quiet_read_only(), failed_reads_muted() as muted:
        try:
            with ocp.StandardCheckpointer() as reader:
                out = reader.restore(where)
        except Exception as e:  # orbax raises many types; all of them mean "this policy cannot be used"
            failure = _first_words(e)
            muted.drain()
    if failure is not None:
        raise CheckpointError(f"{where}: the policy is corrupt or unreadable: {failure}")
    if not isinstance(out, dict) or not isinstance(out.get("actor"), dict):
        raise CheckpointError(f"{where}: holds no 'actor' parameters")
    return out["actor"]


def _first_words(e: Exception, limit: int = 300) -> str:
    """An orbax error as one short line: TensorStore appends its whole spec, a structure
    mismatch every key of the checkpoint (tens of kilobytes), and a shape mismatch advice on
    orbax's restore arguments, which a user of train.py or eval.py cannot pass."""
    text = f"{type(e).__name__}: {e}".split(" See full TensorStore details")[0].split(" Metadata keys:")[0]
    text = text.split("Truncating/padding is disabled")[0]
    text = " ".join(text.split())
    return text if len(text) <= limit else text[:limit] + " ..."




def _check_same(target: dict, restored: dict, where) -> None:
    if set(target) != set(restored):
        missing = sorted(set(target) - set(restored))[:3]
        raise CheckpointError(f"{where}: checkpoint lacks {missing} (or holds extra entries): another config or code")
    for k, x in target.items():
        y = restored[k]
        if tuple(x.shape) != tuple(y.shape) or x.dtype != y.dtype:
            raise CheckpointError(f"{where}: {k} is {y.shape} {y.dtype} in the checkpoint, {x.shape} {x.dtype} expected")
