"""`python -m jaxuav.encoder train --scene scenes/random.toml --out runs/encoder [--steps N]
[--set FIELD=VALUE ...]`: train a depth encoder (`train.train`) and write its checkpoint,
report.json and reconstructions.png into --out.

The defaults (a 144 x 256 camera read at 72 x 128, batches of 64, 4,000 steps) are sized for
one GPU; on a CPU train a tiny one, e.g. `--set camera.height=36 --set camera.width=64
--set batch_size=16 --steps 300`. Bad input (an unknown field, a bad value, a missing scene
file, an output directory that holds an encoder already) is one `error:` line and exit code 2.

The command lives here, not in `__main__.py`, so that the package can re-export `main`: a
package that imports its own `__main__` makes `python -m` run that file twice and warn.
"""

from __future__ import annotations

import argparse
import json
import sys

from jaxuav import fields as F
from jaxuav.encoder.model import EncoderConfig
from jaxuav.encoder.train import EncoderCheckpointError, train
from jaxuav.sim.scene import SceneError, check_trainable, scene_path

FIELDS = F.paths(EncoderConfig)


def fields_help() -> str:
    """Every field's path, type, static/dynamic mark, default and meaning."""
    rows = F.describe(EncoderConfig)
    w_path = max(len(r[0]) for r in rows)
    w_type = max(len(r[1]) for r in rows)
    lines = [f"  {p:<{w_path}}  {t:<{w_type}}  {'S' if k == F.STATIC else 'D'}  = {d}  {doc}"
             for p, t, d, k, doc in rows]
    return ("config fields (FIELD  type  S: static, shapes the program / D: dynamic, a number it reads  "
            "= default  meaning):\n" + "\n".join(lines))


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line (no usage block), exit code 2."""

    def error(self, message):
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


def override(config: EncoderConfig, assignments: list[str]) -> EncoderConfig:
    """`config` with `FIELD=VALUE` strings applied (values read as JSON where they parse,
    else as strings; `camera={"height": 72}` sets only the fields it names)."""
    d = F.to_dict(config)
    for a in assignments:
        if "=" not in a:
            raise F.ConfigError([f"--set {a!r}: expected FIELD=VALUE"])
        key, raw = a.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        d = F.set_path(d, key.strip(), value, FIELDS)
    return F.build(EncoderConfig, d)


def parse(argv=None):
    ap = _Parser(prog="python -m jaxuav.encoder", description=__doc__, epilog=fields_help(),
                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    tr = sub.add_parser("train", help="train an encoder on frames of a scene", description=__doc__,
                        epilog=fields_help(), formatter_class=argparse.RawDescriptionHelpFormatter)
    tr.add_argument("--scene", required=True, help="scene TOML file (or a name in scenes/, e.g. random)")
    tr.add_argument("--out", required=True, help="output directory (must not hold an encoder already)")
    tr.add_argument("--steps", type=int, help="Adam steps (the field `steps`)")
    tr.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="set a config field (listed below), e.g. latent=32 or camera.height=72")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    try:
        sets = list(args.set) + ([f"steps={args.steps}"] if args.steps is not None else [])
        config = override(EncoderConfig(), sets)
        path = scene_path(args.scene)
        if not path.is_file():
            raise SceneError(f"{args.scene}: no such scene file")
        check_trainable(path, "--scene")
        train(path, config, args.out)
    except (F.ConfigError, SceneError, EncoderCheckpointError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
