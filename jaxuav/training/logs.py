"""A run's logs: metrics.jsonl (one JSON row per chunk) and, when tensorboardX is installed,
TensorBoard events beside it."""

from __future__ import annotations

import json
import os
import pathlib
import sys


def read_metrics(path) -> list[dict]:
    """The rows of a run's metrics.jsonl ([] when there is none). An unfinished last line (a
    run killed while writing it) is dropped with a warning; any other bad line is refused with
    its file and line number."""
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
            if not isinstance(row, dict) or not isinstance(row.get("chunk"), int):
                raise ValueError("not a row of a chunk")
        except ValueError as e:
            if i == len(lines) - 1 and not text.endswith("\n"):
                print(f"warning: {path}: line {i + 1} was cut off mid-write; dropped", file=sys.stderr)
                break
            raise ValueError(f"{path}: line {i + 1} is not a metrics row ({e})") from None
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
    """metrics.jsonl holding exactly `rows` (a resumed run drops the rows after its checkpoint),
    written whole or not at all: a resume on a full disk keeps the rows it had."""
    write_atomic(path, "".join(json.dumps(r) + "\n" for r in rows))


def append_row(path, row: dict) -> None:
    with pathlib.Path(path).open("a") as f:
        f.write(json.dumps(row) + "\n")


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
    in which no episode ended: what TensorBoard is given (every curve
    `evaluation.plots.training_curves` draws is one)."""
    means = has_episode_means(row)
    return {k: v for k, v in row.items() if isinstance(v, float) and "/" in k and (means or not k.startswith("episode/"))}


def tensorboard(out, purge_after: int | None = None):
    """A TensorBoard writer when tensorboardX is installed. A resumed run hides the events its
    first run wrote after the checkpoint it resumes from, as metrics.jsonl drops those rows."""
    try:  # an optional dependency: imported where it is used, so that its absence is no error
        from tensorboardX import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tb"), purge_step=None if purge_after is None else purge_after + 1)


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
