"""The config tree: fields declared once with a kind and a doc, derived sizes, JSON and the
migration of run directories written before the tree."""

import dataclasses
import json
import pathlib
import shutil

import pytest

from jaxuav import fields as F
from jaxuav.training import config as C

from repo_scripts import script

V1_RUN = pathlib.Path(__file__).parent / "data" / "run_v1"  # written by jaxuav 0.1.0's train.py


def test_every_field_is_declared_once_with_a_kind_and_a_doc():
    rows = F.describe(C.TrainConfig)
    paths = [r[0] for r in rows]
    assert paths == C.FIELDS and len(set(paths)) == len(paths)
    assert all(kind in (F.STATIC, F.DYNAMIC) and doc for _, _, _, kind, doc in rows), [r for r in rows if not r[4]]
    # No leaf name is declared in two sections (the tree has one place for each concern).
    leaves = [p.rsplit(".", 1)[-1] for p in paths]
    assert len(set(leaves)) == len(leaves), sorted(k for k in leaves if leaves.count(k) > 1)
    kinds = F.kinds(C.TrainConfig)
    assert kinds["env.camera.height"] == kinds["sac.batch_size"] == kinds["net.arch"] == F.STATIC
    assert kinds["sac.gamma"] == kinds["env.rewards.pass_base"] == kinds["env.attitude_limit"] == F.DYNAMIC
    # A field that switches a code path is static, whatever its type.
    assert kinds["env.spread_starts"] == kinds["sac.max_grad_norm"] == kinds["env.z_band"] == F.STATIC
    help_text = C.help_text()
    assert all(p in help_text for p in paths)


def test_derived_sizes_by_hand():
    default = C.derive(C.preset("cpu"))  # MLP-SAC: one position a window; half of 64 windows shown
    assert (default.window, default.sequence_length, default.demo_batch) == (1, 1 + 20, 32)  # n_step 20
    assert C.derive(C.preset("cpu", demo_ratio=0.25)).demo_batch == 16
    with pytest.raises(F.ConfigError, match=r"demo_ratio = 1.0: expected in \(0, 1\)"):
        C.preset("cpu", demo_ratio=1.0)
    with pytest.raises(F.ConfigError, match="demo_ratio = 0.001: 0 of sac.batch_size = 64 windows"):
        C.preset("cpu", demo_ratio=0.001)
    with pytest.raises(F.ConfigError, match="demos = -1: expected >= 0"):
        C.preset("cpu", demos=-1)
    cfg = C.preset("cpu_gtrxl")  # 16 drones, 50 iterations a chunk, window 8, n_step 10, replay 40,000
    d = C.derive(cfg)
    assert (d.window, d.sequence_length) == (8, 8 + 10)
    assert d.replay_capacity == 40_000 // 16
    assert d.env_steps_per_chunk == 50 * 16 and d.iterations == 40 * 50 and d.chunks == 40  # 32,000 / 800
    assert (d.network.mem_len, d.network.ff_dim, d.network.image_hw) == (8, 4 * 48, None)
    mlp = C.derive(C.override(cfg, ["net.arch=mlp", "total_steps=801"]))
    assert (mlp.window, mlp.sequence_length, mlp.chunks, mlp.iterations) == (1, 11, 2, 100)
    cam = C.derive(C.override(cfg, ["env.obs=multimodal", "env.camera.height=128", "env.camera.width=160"]))
    assert cam.network.image_hw == (128, 160)


def test_json_round_trip_and_print_config(capsys):
    cfg = C.override(C.preset("gpu_images"), ["sac.burn_in=2", "env.z_band=[0.2, 2.5]", "net.dtype=bfloat16"])
    d = json.loads(C.to_json(cfg))
    assert d["schema"] == C.SCHEMA and d["env"]["z_band"] == [0.2, 2.5]
    assert C.from_dict(d) == cfg and C.from_dict(d).env.z_band == (0.2, 2.5)
    assert script("train").main(["--preset", "gpu_mlp", "--set", "sac.gamma=0.98", "--print-config"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert C.from_dict(printed) == C.override(C.preset("gpu_mlp"), ["sac.gamma=0.98"])


def test_unknown_fields_are_refused_with_the_nearest_names():
    cfg = C.preset("cpu_gtrxl")
    with pytest.raises(F.ConfigError, match=r"unknown field 'env.sprad_starts' \(did you mean env.spread_starts"):
        C.override(cfg, ["env.sprad_starts=0.5"])
    with pytest.raises(F.ConfigError, match=r"unknown field 'sac.learnig_rate' \(did you mean sac.learning_rate"):
        C.override(cfg, ["sac.learnig_rate=1e-3"])
    with pytest.raises(F.ConfigError, match=r"'spread_starts': it is env.spread_starts now"):
        C.override(cfg, ["spread_starts=0.5"])
    with pytest.raises(F.ConfigError, match=r"'image_hw': it is env.camera.height and env.camera.width now"):
        C.override(cfg, ["image_hw=[128,128]"])
    with pytest.raises(F.ConfigError, match=r"'num_drone'.*did you mean num_drones"):
        C.from_dict({**C.to_dict(cfg), "num_drone": 4})
    with pytest.raises(F.ConfigError, match="unknown field 'seed.x': 'seed' is not a config section"):
        C.override(cfg, ["seed.x=1"])
    with pytest.raises(F.ConfigError, match=r"seed = 99999999999999999999999: expected an integer in \[0, 2\*\*31\)"):
        C.override(cfg, ["seed=99999999999999999999999"])
    with pytest.raises(F.ConfigError, match=r"seed = -1"):
        C.override(cfg, ["seed=-1"])
    # A new run's first chunk may not be longer than the run (no Ctrl-C or time limit acts
    # inside a chunk); a saved config is read as it was trained.
    big = C.override(cfg, ["iters_per_chunk=100000", "total_steps=1600"])
    with pytest.raises(F.ConfigError, match=r"iters_per_chunk = 100000: one chunk is 1,600,000 env steps \(16 drones "
                                            r"a step\), more than total_steps = 1,600; use at most 100"):
        C.check_chunks(big)
    with pytest.raises(F.ConfigError, match=r"total_steps = 8: fewer than one vectorised step of num_drones = 16"):
        C.check_chunks(C.override(cfg, ["total_steps=8"]))
    assert C.from_dict(C.to_dict(big)) == big
    C.check_chunks(cfg)


def test_a_schema_1_config_migrates_field_by_field():
    old = json.loads((V1_RUN / "config.json").read_text())
    assert "schema" not in old and old["agent"] == "gtrxl" and old["image_hw"] == [144, 256]
    cfg = C.from_dict(old)
    assert (cfg.net.arch, cfg.env.obs, cfg.env.max_steps, cfg.env.camera.shape) == ("gtrxl", "sensor", 20, (144, 256))
    assert (cfg.net.gtrxl.d_model, cfg.net.gtrxl.num_heads, cfg.net.gtrxl.num_layers) == (8, 2, 1)
    assert (cfg.sac.window, cfg.sac.batch_size, cfg.num_drones, cfg.checkpoint_replay) == (2, 4, 2, False)
    assert cfg.env.rewards == C.EnvConfig().rewards and cfg.env.spread_starts == 0.0
    # Every field the old file held lands somewhere: migrating it back gives nothing unknown.
    assert set(C.migrate(old)) <= {"schema", *(f.name for f in dataclasses.fields(C.TrainConfig))}
    with pytest.raises(F.ConfigError, match="config schema 3 is not one this version reads"):
        C.from_dict({**C.to_dict(cfg), "schema": 3})
    with pytest.raises(F.ConfigError, match=r"net.arch = 'lstm': expected 'gtrxl' or 'mlp'"):
        C.from_dict({**old, "agent": "lstm"})


@pytest.mark.slow
def test_a_run_directory_written_before_the_tree_evaluates_and_resumes(tmp_path, capsys):
    """eval.py flies the 0.1.0 run's best checkpoint to the numbers 0.1.0's eval.py printed,
    and --resume trains it on, writing config.json in the current schema."""
    expected = json.loads((pathlib.Path(__file__).parent / "data" / "run_v1_eval.json").read_text())["env1"]
    run = tmp_path / "run"
    shutil.copytree(V1_RUN, run)
    assert script("eval").main([str(run), "--episodes", "4", "--no-gif", "--out", str(tmp_path / "eval")]) == 0
    got = json.loads((tmp_path / "eval" / "summary.json").read_text())["scenes"]["env1"]
    assert got["endings"][0]["end_mean"] == expected.pop("end_mean")
    for k, v in expected.items():
        assert got[k] == pytest.approx(v, rel=1e-5, abs=1e-6), k
    assert script("train").main(["--out", str(run), "--resume", "--steps", "60", "--no-progress"]) == 0
    assert "done: 60 env steps" in capsys.readouterr().out
    written = json.loads((run / "config.json").read_text())
    assert written["schema"] == C.SCHEMA and written["net"]["gtrxl"]["d_model"] == 8
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [(r["chunk"], r["env_steps"]) for r in rows] == [(0, 20), (1, 40), (2, 60)]


@pytest.mark.parametrize("backend, name, flags, sets, want", [
    ("cpu", None, {}, [], "cpu"),
    ("cpu", None, {"net": {"arch": "gtrxl"}}, [], "cpu_gtrxl"),
    ("cpu", None, {}, ["env.obs=multimodal"], "cpu_gtrxl"),  # a set picks the preset as a flag does
    ("cpu", None, {}, ["algo=ppo"], "cpu_ppo"),
    ("gpu", None, {}, ["algo=ppo"], "gpu_ppo"),
    ("gpu", None, {"env": {"obs": "multimodal"}}, [], "gpu_encoder"),
    ("gpu", None, {}, ["env.obs=multimodal"], "gpu_encoder"),
    ("gpu", None, {"env": {"obs": "multimodal"}}, ["encoder=end_to_end"], "gpu_images"),  # the CNN: sized for images
    ("gpu", None, {"env": {"obs": "multimodal"}}, ["encoder=null"], "gpu_images"),
    ("gpu", None, {"env": {"obs": "multimodal"}}, ["encoder=runs/enc"], "gpu_encoder"),
    ("gpu", None, {}, ["net.arch=mlp"], "gpu_mlp"),
    ("gpu", "cpu", {}, ["net.arch=gtrxl"], "cpu"),  # a named preset stays, whatever the sets
])
def test_resolve_picks_the_preset_train_py_uses(backend, name, flags, sets, want):
    chosen, cfg = C.resolve(backend, name, flags, sets)
    assert chosen == want
    assert cfg == C.override(C.preset(want, **flags), sets)


def test_encoder_end_to_end_is_the_cnn_and_auto_waits_for_the_run():
    """`encoder = "end_to_end"` is the paper's CNN (null, as the run records it); "auto" is
    resolved by the run (jaxuav/encoder/cache.py) and names no encoder before."""
    from jaxuav.training import program

    images = C.preset("gpu_images")
    assert C.override(images, ["encoder=end_to_end"]) == images and images.encoder is None
    auto = C.override(C.preset("gpu", env={"obs": "multimodal"}), ["encoder=auto"])
    assert auto.encoder == "auto" and C.from_dict(json.loads(C.to_json(auto))) == auto
    with pytest.raises(ValueError, match="encoder = 'auto' names no encoder until a run resolves it"):
        program.load_encoder(auto)
