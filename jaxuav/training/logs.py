"""A run's logs: metrics.jsonl (one JSON row per chunk), episodes.jsonl (one per training
episode, `training.episodes`) and, when tensorboardX is installed,
TensorBoard events beside it (the config as hparams, every `group/name` metric as a scalar,
images); with a project, the same in Weights & Biases when wandb is installed (`RunLogs`)."""

from __future__ import annotations

import json
import os
import pathlib
import secrets
import sys

import numpy as np

from jaxuav.training.curriculum import JUDGED, JUDGED_SUCCESS


# Beside metrics.jsonl: one row per training episode, in the order they ended
# (`training.episodes`; docs/training.md, "The run directory").
EPISODES = "episodes.jsonl"


def read_metrics(path) -> list[dict]:
    """The rows of a run's metrics.jsonl ([] when there is none). An unfinished last line (a
    run killed while writing it) is dropped with a warning; any other bad line is refused with
    its file and line number."""
    return _read_rows(path, "chunk", "a metrics row")


def read_episodes(path) -> list[dict]:
    """The rows of a run's episodes.jsonl (or its run directory), as `read_metrics` reads
    metrics.jsonl: [] when there is none, a line cut off mid-write dropped with a warning."""
    path = pathlib.Path(path)
    return _read_rows(path / EPISODES if path.is_dir() else path, "episode", "an episode row")


def _read_rows(path, index: str, what: str) -> list[dict]:
    """The JSON rows of `path`, each a dict with the integer `index`."""
    path = pathlib.Path(path)
    if not path.exists():
        return []
    text = path.read_text()
    lines = text.splitlines()
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            if not isinstance(row, dict) or not isinstance(row.get(index), int):
                raise ValueError(f"no integer {index!r}")
        except ValueError as e:
            if i == len(lines) - 1 and not text.endswith("\n"):
                print(f"warning: {path}: line {i + 1} was cut off mid-write; dropped", file=sys.stderr)
                break
            raise ValueError(f"{path}: line {i + 1} is not {what} ({e})") from None
        rows.append(row)
    return rows


def write_atomic(path, text: str) -> None:
    """`path` holding `text`, written whole or not at all: into a temporary file beside it,
    then renamed over it, so that a full disk leaves the file as it was (or absent), never
    empty or cut short. An OSError names `path`, not the temporary file."""
    path = pathlib.Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with tmp.open("w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise OSError(e.errno, e.strerror or str(e), str(path)) from None


def write_rows(path, rows: list[dict]) -> None:
    """metrics.jsonl (or episodes.jsonl) holding exactly `rows` (a resumed run drops the rows
    after its checkpoint), written whole or not at all: a resume on a full disk keeps the rows
    it had."""
    write_atomic(path, "".join(json.dumps(r) + "\n" for r in rows))


def append_row(path, row: dict) -> None:
    append_rows(path, [row])


def append_rows(path, rows: list[dict]) -> None:
    """`rows` at the end of `path`, in one write."""
    with pathlib.Path(path).open("a") as f:
        f.write("".join(json.dumps(r) + "\n" for r in rows))


def log_scalars(writer, row: dict, step: int) -> None:
    """The row's `scalars` as TensorBoard scalars at `step`."""
    if writer is None:
        return
    for k, v in scalars(row).items():
        writer.add_scalar(k, v, step)


def has_episode_means(row: dict) -> bool:
    """Whether the row's `episode/` metrics are means over episodes: a chunk in which no
    episode ended writes 0 for each (program.run_chunk), which is no episode's value."""
    return row.get("chunk/episodes", 1.0) > 0


def scalars(row: dict) -> dict:
    """The row's float metrics, those named `group/name`, but the `episode/` ones of a chunk
    in which no episode ended and the curriculum's success rate of one in which it judged no
    episode (both written as 0, no episode's value): what TensorBoard and W&B are given
    (every curve `evaluation.plots.training_curves` draws is one)."""
    means, judged = has_episode_means(row), row.get(JUDGED, 1.0) > 0
    return {k: v for k, v in row.items() if isinstance(v, float) and "/" in k
            and (means or not k.startswith("episode/")) and (judged or k != JUDGED_SUCCESS)}


def flat_hparams(tree: dict, prefix: str = "") -> dict:
    """A config's dict as {dotted path: bool, int, float or str}: what TensorBoard's hparams
    and W&B's config hold; a list or None is written as its JSON text ('[64, 64]', 'null')."""
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(flat_hparams(v, f"{prefix}{k}."))
        elif isinstance(v, (bool, int, float, str)):
            out[prefix + k] = v
        else:
            out[prefix + k] = json.dumps(v)
    return out


# The evaluation metrics TensorBoard's HParams table shows beside each run's config (their last
# values, from the run's own scalars).
HPARAM_METRICS = ("eval/success_rate", "eval/obstacles_passed", "eval/first_obstacle_rate", "eval/return")


def tensorboard(out, purge_after: int | None = None, hparams: dict | None = None):
    """A TensorBoard writer when tensorboardX is installed. A resumed run hides the events its
    first run wrote after the checkpoint it resumes from, as metrics.jsonl drops those rows.
    `hparams` (`flat_hparams` of the config) are written once per run: into a tb/ that holds
    no events yet, so a resume, whose config is the first run's, adds no second copy."""
    try:  # an optional dependency: imported where it is used, so that its absence is no error
        from tensorboardX import SummaryWriter
    except ImportError:
        return None
    fresh = not any(pathlib.Path(out, "tb").glob("events.out.tfevents.*"))
    writer = SummaryWriter(str(out / "tb"), purge_step=None if purge_after is None else purge_after + 1)
    if hparams is not None and fresh:
        log_hparams(writer, hparams)
    return writer


def log_hparams(writer, hparams: dict) -> None:
    """`hparams` in the run's own event file, where the HParams dashboard pairs them with the
    run's HPARAM_METRICS (tensorboardX's `add_hparams` writes them into a new run of their
    own instead, one more per call), and as a text summary 'config'."""
    from tensorboardX.summary import hparams as hparams_summary  # where a writer exists: tensorboardX's import is slow

    experiment, session_start, _ = hparams_summary(hparams, {k: None for k in HPARAM_METRICS})
    writer.file_writer.add_summary(experiment)
    writer.file_writer.add_summary(session_start)
    lines = "\n".join(f"    {k} = {v}" for k, v in hparams.items())  # indented: markdown's code block
    writer.add_text("config", lines, 0)


def log_image(writer, tag: str, image, step: int) -> None:
    """One image (uint8 [H, W] grayscale or [H, W, 3] RGB) at `step`."""
    if writer is None:
        return
    image = np.asarray(image)
    writer.add_image(tag, image, step, dataformats="HW" if image.ndim == 2 else "HWC")


class WandbMissing(ValueError):
    """A W&B project was asked for and wandb is not installed (or cannot start a run)."""


def require_wandb(project: str):
    """The wandb module, or WandbMissing in one line saying how to install it."""
    try:
        import wandb  # optional (the wandb extra): imported only when asked for
    except ImportError:
        raise WandbMissing(f"--wandb {project}: the wandb package is not installed; install it with "
                           "pip install 'jaxuav[wandb]' (or pip install wandb), or leave out --wandb") from None
    return wandb


WANDB_ID_FILE = "wandb_id"  # in the run directory: the W&B run a resume goes on logging into


def wandb_run(out, project: str, hparams: dict, resume: bool):
    """A W&B run of `project` for the run directory `out`, named after it, with `hparams` as
    its config. A resume logs into the run its first invocation started (its id is kept in
    `out`/WANDB_ID_FILE), so there is one W&B run per run directory; a new run starts a new
    one. W&B's own files go into `out`/wandb."""
    wandb = require_wandb(project)
    out = pathlib.Path(out)
    id_file = out / WANDB_ID_FILE
    run_id = id_file.read_text().strip() if resume and id_file.is_file() else secrets.token_hex(8)
    try:
        run = wandb.init(project=project, name=out.name, dir=str(out), id=run_id, resume="allow")
        # Updated, not given to init: a resume may change total_steps, which init refuses.
        run.config.update(hparams, allow_val_change=True)
    except Exception as e:  # wandb's own errors (no login, no network): its one line, not a traceback
        raise WandbMissing(f"--wandb {project}: wandb could not start a run: {e}") from None
    write_atomic(id_file, run_id + "\n")
    return run


class RunLogs:
    """Where a run's metrics go besides metrics.jsonl: TensorBoard (`tensorboard`, None
    without tensorboardX) and a W&B run (`wandb_run`, None without a project). Both are
    given every `scalars` of each row at its env steps, and the same images."""

    def __init__(self, writer=None, wandb=None):
        self.writer, self.wandb = writer, wandb
        self._axes = set()  # metric groups W&B plots against env steps already

    def scalars(self, row: dict, step: int) -> None:
        log_scalars(self.writer, row, step)
        if self.wandb is not None:
            values = scalars(row)
            self._against_env_steps(values)
            self.wandb.log({"env_steps": step, **values})

    def image(self, tag: str, image, step: int) -> None:
        log_image(self.writer, tag, image, step)
        if self.wandb is not None:
            import wandb  # present: this run's W&B run was started with it

            self._against_env_steps({tag: None})
            self.wandb.log({"env_steps": step, tag: wandb.Image(image)})

    def _against_env_steps(self, values: dict) -> None:
        """Env steps as W&B's x axis for every group logged: W&B's own step counts calls to
        `log` and only grows, so a resume's rows (those past its checkpoint were logged once
        already) would be drawn after the first run's last instead of at their env steps."""
        for group in {k.split("/", 1)[0] for k in values} - self._axes:
            self.wandb.define_metric(f"{group}/*", step_metric="env_steps")
            self._axes.add(group)

    def close(self) -> None:
        close_tensorboard(self.writer)
        if self.wandb is not None:
            self.wandb.finish()


def close_tensorboard(writer) -> None:
    """Close a `tensorboard` writer. On a full disk the events it still holds cannot be
    written; they are dropped (metrics.jsonl holds the same numbers) and its files marked
    closed, so that neither this close nor the one tensorboardX runs at exit raises over the
    error that stopped the run."""
    if writer is None:
        return
    try:
        writer.close()
    except (OSError, ValueError):  # ValueError: a flush of the file the failed one closed
        # The rest of tensorboardX's own close, but the flush: its thread stopped (else it
        # reports a closed queue at exit) and its files marked closed.
        for file_writer in getattr(writer, "all_writers", {}).values():
            events = file_writer.event_writer
            if events._worker is not None:
                events._worker.stop()
                events._worker = None
            events._closed = True
