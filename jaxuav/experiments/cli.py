"""`python -m jaxuav.experiments SPEC.toml [--out DIR] [--at-once N] [--seeds-in-one-program]
[--dry-run | --table-only]`: train every run of an experiment's grid (`spec`) not yet done, one
train.py process after another (or N at a time; or a process for each row's seeds), then
write results.md, results.json and curves-<corridor>-<obs>.png into DIR (default
runs/<name>). Stopped (Ctrl-C, a lost machine), the same command goes on where it stopped.

Exit status: 0 when every run is done, 1 when one failed (the others still ran; the command
tries it again), 2 for a bad spec (one `error:` line naming the file, the field and the
value; nothing runs), 130 when interrupted.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import pathlib
import subprocess
import sys

from jaxuav.experiments import run as R
from jaxuav.experiments import spec as S
from jaxuav.experiments import table


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line (no usage block), exit code 2."""

    def error(self, message):
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


@functools.lru_cache(maxsize=1)
def _backend() -> str:
    """JAX's default backend, asked of a process of its own: this one starts no device client,
    which on a GPU would hold its memory while the runs it launches need it."""
    try:
        return subprocess.run([sys.executable, "-c", "import jax; print(jax.default_backend())"], capture_output=True,
                              text=True, check=True, timeout=300).stdout.strip().splitlines()[-1]
    except (subprocess.SubprocessError, OSError, IndexError) as e:
        raise S.ExperimentError(f"cannot start JAX to learn its backend: {e}") from None


def _positive(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"{n}: expected >= 1")
    return n


def parse(argv=None):
    ap = _Parser(prog="python -m jaxuav.experiments", description=__doc__,
                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("spec", help="the experiment's TOML file (see jaxuav/experiments/spec.py, or experiments/)")
    ap.add_argument("--out", help="its folder (default runs/<name>)")
    ap.add_argument("--at-once", type=_positive, default=1, metavar="N",
                    help="train up to N runs at a time on the one device, each with 1/N of its memory (default 1); "
                         "their wall-clock figures are then a shared device's")
    ap.add_argument("--seeds-in-one-program", action="store_true",
                    help="train each row's seeds as one program (train.py --seeds), as the spec's "
                         "seeds_in_one_program = true does; its runs go to <row>/s<seed>, so give it a folder of its own")
    what = ap.add_mutually_exclusive_group()
    what.add_argument("--dry-run", action="store_true", help="print every run's command and status; run nothing")
    what.add_argument("--table-only", action="store_true", help="write the tables and figures from the runs so far")
    return ap.parse_args(argv)


def _status(spec: S.Spec, cell: S.Cell, out: pathlib.Path) -> str:
    """A run's status for --dry-run: cell.json's, or 'untested' when it is trained and its test
    flights are not yet flown."""
    record = R.read_status(spec.run_dir(cell, out))
    status = record.get("status", "not run")
    if status == "done" and not R.flown(spec, record):
        return "untested"
    return status


def main(argv=None, launch=None) -> int:
    args = parse(argv)
    try:
        spec = S.load(args.spec, _backend())
        if args.seeds_in_one_program:
            spec = dataclasses.replace(spec, seeds_in_one_program=True)
        out = pathlib.Path(args.out or f"runs/{spec.name}")
        if out.exists() and not out.is_dir():
            raise S.ExperimentError(f"--out {out}: is a file, not a directory")
        if not args.dry_run and not args.table_only and launch is None and not R.TRAIN.is_file():
            raise S.ExperimentError(f"{R.TRAIN}: no such file; the runner starts train.py from a source "
                                    f"checkout (pip install -e .)")
        if args.dry_run:
            # A line a run, or with seeds in one program a line a row: its seeds' statuses.
            for unit in spec.rows() if spec.seeds_in_one_program else [[c] for c in spec.cells()]:
                print(f"{' / '.join(_status(spec, c, out) for c in unit):>11}  {R.command(spec, unit[0], out)}")
            return 0
        statuses = {}
        if not args.table_only:
            programs = f", a program for each of its {len(spec.rows())} rows" if spec.seeds_in_one_program else ""
            print(f"{spec.name}: {len(spec.cells())} runs{programs} into {out}", flush=True)
            statuses = R.run(spec, out, **({"launch": launch} if launch else {}), say=lambda s: print(s, flush=True),
                             at_once=args.at_once)
        out.mkdir(parents=True, exist_ok=True)
        for p in table.write(spec, out):
            print(f"wrote {p}")
    except (S.ExperimentError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"error: {e.filename}: {e.strerror}" if e.filename else f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted; the same command goes on where it stopped", file=sys.stderr)
        return 130
    bad = sorted(n for n, s in statuses.items() if s != "done")
    if any(statuses[n] == "interrupted" for n in bad):
        print(f"interrupted; the same command goes on from {out}", file=sys.stderr)
        return 130
    if bad:
        print(f"{len(bad)} run(s) failed: {', '.join(bad)}; each one's train.log (test.log for its test flights) says why, and the same command "
              f"tries them again", file=sys.stderr)
        return 1
    return 0
