"""Seeds in one program (`runner.fit_seeds`, `train.py --seeds`): each seed is its own run.

The equality checks run in a process of their own at XLA's optimisation level 1: at the
suite's level 0 (tests/conftest.py) the CPU backend of jax 0.10.2 returned one seed's actor
gradient of the seed-vmapped program as NaN, where level 1 and the default give that seed's
own run's (0.4500459 both, on the MLP probe at its first learning iterations)."""

import json
import os
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

from jaxuav.training import checkpoint as ckpt
from jaxuav.training import runner

from probe_envs import OneStep
from test_train import RESUME_CASES, Stop, _strip, probe_cfg


def _same(rows, alone):
    """Rows of one program and of lone runs: the same keys and counts, floats to float32
    rounding (vmap batches the matmuls, which then sum in another order)."""
    assert [sorted(r) for r in rows] == [sorted(r) for r in alone]
    for r, q in zip(rows, alone):
        for k, v in r.items():
            if isinstance(v, float):
                assert v == pytest.approx(q[k], rel=1e-5, abs=1e-6), (r["chunk"], k)
            else:
                assert v == q[k], (r["chunk"], k)


def seeds_match_their_own_runs(tmp_path: pathlib.Path, case: str, whole: bool):
    """Two seeds in one program: each run's rows and parameters are those of its own `fit`
    to float32 rounding (measured: rows within 5.4e-7 relative, parameters within 2.1e-4
    after 4 chunks), its directory holds its own rows and checkpoint, and the seeds differ.
    `whole`: also, cut at a checkpoint, both resume together to the same rows, bit for bit,
    and a time limit stops both at one chunk."""
    kw, make_env = RESUME_CASES[case]
    cfgs = [probe_cfg(**kw, seed=s) for s in (3, 4)]
    outs = [tmp_path / f"s{c.seed}" for c in cfgs]
    together = runner.fit_seeds(cfgs, outs, env=make_env())
    for cfg, out, (ts, rows) in zip(cfgs, outs, together):
        alone_ts, alone = runner.fit(cfg, tmp_path / f"alone{cfg.seed}", env=make_env())
        assert [r["chunk"] for r in rows] == [0, 1, 2, 3]
        _same(_strip(rows), _strip(alone))
        for x, y in zip(jax.tree.leaves(ts.actor), jax.tree.leaves(alone_ts.actor)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-3)
        assert ckpt.read_meta(out, "last")["config"]["seed"] == cfg.seed
        assert [json.loads(l)["chunk"] for l in (out / "metrics.jsonl").read_text().splitlines()] == [0, 1, 2, 3]
    assert _strip(together[0][1]) != _strip(together[1][1])
    if not whole:
        return

    def stop_after_checkpoint(row, n):
        if row["chunk"] == 1:
            raise Stop

    cut = [tmp_path / f"cut{c.seed}" for c in cfgs]
    with pytest.raises(Stop):
        runner.fit_seeds(cfgs, cut, env=make_env(), progress=[None, stop_after_checkpoint])
    resumed = runner.fit_seeds(cfgs, cut, resume=True, env=make_env())
    for (_, rows), (_, full) in zip(resumed, together):
        assert _strip(rows) == _strip(full)
    limited = [tmp_path / f"limit{c.seed}" for c in cfgs]
    for out, (_, rows) in zip(limited, runner.fit_seeds(cfgs, limited, env=make_env(), time_limit_s=0.0)):
        assert [r["chunk"] for r in rows] == [0] and rows[0]["stopped"] == "time_limit" and "eval/return" in rows[0]
        assert ckpt.read_meta(out, "last")["chunk"] == 0


@pytest.mark.slow
def test_seeds_in_one_program_are_their_own_runs(tmp_path):
    # The MLP probe through every path (rows, checkpoints, a resume, a time limit); GTrXL's
    # carried memory through the rows and parameters.
    flags = os.environ.get("XLA_FLAGS", "").replace("--xla_backend_optimization_level=0", "")
    env = dict(os.environ, XLA_FLAGS=f"{flags} --xla_backend_optimization_level=1".strip())
    code = ("import pathlib, sys, test_seeds as T; root = pathlib.Path(sys.argv[1]); "
            "T.seeds_match_their_own_runs(root / 'mlp', 'mlp', True); "
            "T.seeds_match_their_own_runs(root / 'gtrxl', 'gtrxl', False); print('ok')")
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=pathlib.Path(__file__).resolve().parent,
                       env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0 and p.stdout.strip().endswith("ok"), p.stdout[-3000:] + p.stderr[-3000:]


def test_seeds_of_one_program_are_refused_where_they_differ(tmp_path):
    a, b = probe_cfg(seed=1), probe_cfg(seed=2, sac=dict(batch_size=16))
    with pytest.raises(ValueError, match=r"s2: its config differs from .*s1's in sac.batch_size"):
        runner.fit_seeds([a, b], [tmp_path / "s1", tmp_path / "s2"], env=OneStep())
    with pytest.raises(ValueError, match=r"seeds \[1, 1\]: each run of one program needs a seed of its own"):
        runner.fit_seeds([a, a], [tmp_path / "s1", tmp_path / "s2"], env=OneStep())
    assert not (tmp_path / "s1").exists() and not (tmp_path / "s2").exists()
