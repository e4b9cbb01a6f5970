"""`python -m jaxuav.export RUN [--which best|last] --format onnx|stablehlo [--out FILE]`:
write a trained policy (`evaluation.restore.load_policy`) as ONNX or StableHLO, with its
sidecar `FILE.json` (see the package's docstring for the inputs and outputs).

RUN is a run directory, its checkpoints/best or checkpoints/last directory, or a step
directory; --out defaults to <run>/export/<best|last>-<env steps>.<onnx|stablehlo>. Bad input
(no such run, a corrupt checkpoint, a missing converter) is one `error:` line and exit code 2.

The command lives here, not in `__main__.py`, so that `python -m` runs it once.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from jaxuav import export as X
from jaxuav.evaluation.restore import load_policy
from jaxuav.training.checkpoint import CheckpointError


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line (no usage block), exit code 2."""

    def error(self, message):
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


def parse(argv=None):
    ap = _Parser(prog="python -m jaxuav.export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="run dir, checkpoints/{best,last} dir or a step dir")
    ap.add_argument("--which", choices=["best", "last"], default="best", help="for a run dir (default best)")
    ap.add_argument("--format", choices=X.FORMATS, required=True)
    ap.add_argument("--out", help="output file (default <run>/export/<best|last>-<env steps>.<format>)")
    ap.add_argument("--platform", action="append", choices=["cpu", "cuda", "rocm", "tpu"],
                    help="stablehlo: a platform to lower for (repeatable; default cpu)")
    return ap.parse_args(argv)


def default_out(step_dir: pathlib.Path, fmt: str) -> pathlib.Path:
    """<run>/export/<best|last>-<step>.<ext> for a step directory of a run's checkpoints, else
    policy-<step>.<ext> in the current directory."""
    name = f"{step_dir.parent.name}-{step_dir.name}{X.SUFFIX[fmt]}"
    if step_dir.parent.parent.name == "checkpoints":
        return step_dir.parent.parent.parent / "export" / name
    return pathlib.Path(f"policy-{step_dir.name}{X.SUFFIX[fmt]}")


def _shape(s) -> str:
    return f"{s.dtype}{list(s.shape)}"


def main(argv=None) -> int:
    args = parse(argv)
    if args.platform and args.format != "stablehlo":
        print("error: --platform is for --format stablehlo (an ONNX file runs wherever its runtime does)", file=sys.stderr)
        return 2
    try:
        policy = load_policy(args.run, args.which)
        if policy.source == "state":
            print(f"{policy.step_dir}: written before checkpoints held the policy item; restored from the "
                  "training state (the env is built for it)")
        out = pathlib.Path(args.out) if args.out else default_out(policy.step_dir, args.format)
        written = X.export(policy, args.format, out, tuple(args.platform or ("cpu",)))
    except (CheckpointError, X.ExportError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    inputs, outputs = X.signature(policy)
    print(f"wrote {written[0]} ({written[0].stat().st_size / 1024:.1f} KiB) and {written[1].name}: "
          f"{policy.config.net.arch} policy of {policy.step_dir}")
    print("  inputs:  " + ", ".join(f"{n} {_shape(s)}" for n, s in inputs))
    print("  outputs: " + ", ".join(f"{n} {_shape(s)}" for n, s in outputs))
    return 0
