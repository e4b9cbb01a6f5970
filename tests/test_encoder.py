"""The depth encoder (jaxuav/encoder): shapes, the collision target on hand-computed cases,
frames as the environment renders them, a tiny CPU training that beats the mean frame, the
checkpoint round trip and its refusals, and the command line's bad inputs."""

import json
import math
import os
import pathlib
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxuav import encoder as E
from jaxuav.fields import ConfigError
from jaxuav.sim import camera as cam
from jaxuav.sim import scene as sc

TINY_CAMERA = cam.Camera(height=36, width=64)
TINY = E.EncoderConfig(camera=TINY_CAMERA, channels=(8, 16, 32), latent=16, batch_size=16, steps=300,
                       chunk_steps=100, eval_frames=128, learning_rate=2e-3)

FAMILY = """
name = "tiny_family"
[corridor]
length = 20.0
width = 4.0
height = 3.0
goal_y = 16.0
start = [0.0, 0.0, 1.0]
start_jitter = [0.5, 0.5, 0.3]

[[obstacle]]
kind = "cylinder"
y = { uniform = [4.0, 7.0] }
x = { uniform = [-1.0, 1.0] }
radius = { uniform = [0.3, 0.6] }

[[obstacle]]
kind = "sphere"
pos = [{ uniform = [-1.0, 1.0] }, { uniform = [9.0, 11.0] }, { uniform = [1.0, 2.0] }]
radius = { uniform = [0.3, 0.6] }

[[obstacle]]
kind = "beam"
y = { uniform = [12.0, 14.0] }
z = { uniform = [1.0, 2.0] }
thickness = { uniform = [0.4, 0.8] }
"""

# A sphere straight ahead of (0, 0, 1.5) and a box ahead of (-1.2, 0, 1.5).
FIXED = """
name = "hand"
[corridor]
length = 20.0
width = 4.0
height = 3.0
goal_y = 16.0
start = [0.0, 0.0, 1.0]
start_jitter = [0.1, 0.1, 0.1]

[[obstacle]]
kind = "sphere"
pos = [0.0, 10.0, 1.5]
radius = 0.5

[[obstacle]]
kind = "box"
pos = [-1.2, 6.0, 1.5]
size = [1.0, 1.0, 1.0]
euler = [0.0, 0.0, 0.0]
"""


@pytest.fixture(scope="module")
def family(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "tiny_family.toml"
    path.write_text(FAMILY)
    return path


@pytest.fixture(scope="module")
def world(family):
    return sc.load_world(family)


# TINY through the command line: the fields it sets, as --set arguments.
TINY_ARGS = ["--steps", "300", "--set", "camera.height=36", "--set", "camera.width=64", "--set", "channels=[8,16,32]",
             "--set", "latent=16", "--set", "batch_size=16", "--set", "chunk_steps=100", "--set", "eval_frames=128",
             "--set", "learning_rate=2e-3"]


@pytest.fixture(scope="module")
def run(family, tmp_path_factory):
    """One tiny training through `python -m jaxuav.encoder train`, shared by the tests that
    read its outputs. Its own process compiles at XLA's default optimisation level, not the
    suite's level 0 (tests/conftest.py): the training is bound by running its 300 steps,
    every frame rendered, which level 0 makes about 4x slower (121 s against 31 s for the
    whole training on the 2-core CPU)."""
    out = tmp_path_factory.mktemp("enc") / "run"
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "").replace("--xla_backend_optimization_level=0", ""))
    p = subprocess.run([sys.executable, "-m", "jaxuav.encoder", "train", "--scene", str(family), "--out", str(out),
                        *TINY_ARGS], capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr
    return out, json.loads((out / "report.json").read_text()), p.stdout.splitlines()


def _quat_x(deg):
    a = math.radians(deg) / 2
    return jnp.array([math.cos(a), math.sin(a), 0.0, 0.0], jnp.float32)


def _quat_z(deg):
    a = math.radians(deg) / 2
    return jnp.array([math.cos(a), 0.0, 0.0, math.sin(a)], jnp.float32)


# ----------------------------------------------------------------------------- model


def test_encoder_and_decoder_shapes_dtypes_and_vmap():
    ae = E.make_autoencoder(TINY)
    assert TINY.input_hw == (18, 32)
    assert E.stage_shapes(TINY) == [(18, 32), (9, 16), (5, 8), (3, 4)]
    params = ae.init(jax.random.PRNGKey(0))
    images = jax.random.randint(jax.random.PRNGKey(1), (3, 36, 64), 0, 256).astype(jnp.uint8)

    @jax.jit
    def run(params, images):
        z = ae.encode(params, images)
        return (z, ae.encode(params, images[1]), jax.vmap(ae.encode, in_axes=(None, 0))(params, images),
                ae.decode(params, z), ae.decode(params, z[0]), ae.preprocess(images[0]))

    z, one, mapped, y, y0, x = run(params, images)
    assert z.shape == (3, 16) and z.dtype == jnp.float32 and one.shape == (16,)
    np.testing.assert_allclose(one, z[1], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(mapped, z, rtol=1e-5, atol=1e-6)
    assert y.shape == (3, 18, 32) and y.dtype == jnp.float32 and y0.shape == (18, 32)
    np.testing.assert_allclose(y0, y[0], rtol=1e-5, atol=1e-6)
    assert float(jnp.min(y)) >= 0.0 and float(jnp.max(y)) <= 1.0
    assert float(jnp.std(z)) > 0  # not a constant map
    # The encoder reads the max of gray (the nearest depth) over each 2 x 2 block.
    assert x.shape == (18, 32)
    assert float(x[4, 7]) * 255 == pytest.approx(np.max(np.asarray(images[0])[8:10, 14:16]), abs=1e-4)
    # The env's default camera at the default sizes, by shapes alone.
    big = E.make_autoencoder(E.EncoderConfig())
    p = jax.eval_shape(big.init, jax.random.PRNGKey(0))
    assert jax.eval_shape(big.encode, p, jax.ShapeDtypeStruct((144, 256), jnp.uint8)).shape == (64,)
    assert jax.eval_shape(big.decode, p, jax.ShapeDtypeStruct((5, 64), jnp.float32)).shape == (5, 72, 128)
    with pytest.raises(ValueError, match="reads the camera's 36 x 64 frames"):
        ae.encode(params, images[:, :32])


def test_config_refuses_bad_values_by_name():
    with pytest.raises(ConfigError, match="downsample = 5: expected a divisor of camera.height = 144"):
        E.EncoderConfig(downsample=5)
    with pytest.raises(ConfigError, match="target = 'edges': expected 'depth' or 'collision'"):
        E.EncoderConfig(target="edges")
    with pytest.raises(ConfigError, match="latent = 0: expected an integer >= 1"):
        E.EncoderConfig(latent=0)
    with pytest.raises(ConfigError, match=r"channels = \[\]"):
        E.EncoderConfig(channels=())
    with pytest.raises(ConfigError, match="learning_rate = -0.1"):
        E.EncoderConfig(learning_rate=-0.1)


# ----------------------------------------------------------------------------- data


def test_collision_target_on_hand_computed_cases():
    """Centre pixels of a 9 x 9 camera (the centre ray is body +y): the depth of each surface
    and of its inflation by r = 0.25 m."""
    world = sc.compile(sc.loads(FIXED, "hand.toml"))
    camera = cam.Camera(height=9, width=9)
    r = 0.25

    @jax.jit
    def both(pos, quat):
        return (cam.render_depth(world, world.nominal, pos, quat, camera),
                E.collision_depth(world, world.nominal, pos, quat, camera, r))

    ident = jnp.array([1.0, 0.0, 0.0, 0.0])
    cases = [  # pose, plain depth, inflated depth at the centre pixel
        ((0.0, 0.0, 1.5), ident, 10.0 - 0.5, 10.0 - 0.5 - r),  # sphere: distance - (radius + r)
        ((-1.2, 0.0, 1.5), ident, 5.5, 5.5 - r),  # box front face at y = 5.5
        ((0.0, 0.0, 1.5), _quat_x(-30.0), 1.5 / 0.5, (1.5 - r) / 0.5),  # floor, 30 degrees down
        ((0.0, 0.0, 1.5), _quat_z(-90.0), 2.0, 2.0 - r),  # right wall at x = 2
    ]
    for pos, quat, plain, inflated in cases:
        d, c = both(jnp.array(pos, jnp.float32), quat)
        assert float(d[4, 4]) == pytest.approx(plain, abs=1e-4), (pos, quat)
        assert float(c[4, 4]) == pytest.approx(inflated, abs=1e-4), (pos, quat)
    # The inflated layout's own numbers: radii and half sizes grow by r, planes move inward.
    grown = E.inflate(world, world.nominal, r)
    sphere, box = sc.NUM_WALLS, sc.NUM_WALLS + 1
    assert float(grown.geom_size[sphere, 0]) == pytest.approx(0.75)
    np.testing.assert_allclose(grown.geom_size[box], [0.75, 0.75, 0.75], atol=1e-6)
    np.testing.assert_allclose(grown.geom_pos[0], [0.0, 0.0, r], atol=1e-6)  # floor
    np.testing.assert_allclose(grown.geom_pos[3], [2.0 - r, 0.0, 0.0], atol=1e-6)  # right wall


@pytest.mark.slow
def test_frames_are_the_envs_images_and_the_target_is_nearer_by_the_radius(world):
    cfg = TINY
    r = cfg.drone_radius
    f = jax.device_get(jax.jit(E.make_frames(world, cfg))(jax.random.split(jax.random.PRNGKey(7), 24)))

    @jax.jit
    def check(f):
        # What CorridorEnv.observe renders for these poses and layouts, and the inflated depth.
        depth = jax.vmap(lambda l, p, q: cam.render_depth(world, l, p, q, cfg.camera))(f.layout, f.pos, f.quat)
        coll = jax.vmap(lambda l, p, q: E.collision_depth(world, l, p, q, cfg.camera, r))(f.layout, f.pos, f.quat)
        sdf = jax.vmap(lambda l, p: E.clearance(world, l, p))(f.layout, f.pos)  # checked against World.sdf below
        return cam.to_grayscale(depth, cfg.camera.max_range), depth, coll, sdf

    gray, depth, coll, sdf = jax.device_get(check(f))
    cylinder_y = f.layout.geom_pos[:, sc.NUM_WALLS, 1]
    assert f.image.dtype == np.uint8 and f.image.shape == (24, 36, 64)
    np.testing.assert_array_equal(f.image, gray)
    np.testing.assert_array_equal(f.target, np.asarray(cam.to_grayscale(coll, cfg.camera.max_range)))
    # Every pose is collision-free, and `clearance` is its drone sphere's surface distance
    # (or less, within r of the beam's edges, where the inflated box is a superset).
    assert np.all(sdf > r) and np.all(f.clearance > 0)
    assert np.all(f.clearance <= sdf - r + 1e-5)
    assert np.mean(np.abs(f.clearance - (sdf - r)) < 1e-5) > 0.8
    # Attitudes within the tilt and yaw spreads.
    q = f.quat
    tilt = np.degrees(np.arccos(np.clip(1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2), -1, 1)))
    assert np.all(tilt <= cfg.max_tilt_deg + 1e-3) and tilt.max() > 5.0
    # Every hit at depth d is at most d - r on the inflated obstacles.
    hit = depth < cfg.camera.max_range
    assert hit.mean() > 0.5
    assert np.all(coll[hit] <= depth[hit] - r + 1e-3)
    assert np.all(coll <= depth + 1e-4)
    # The family draws a new layout per frame.
    assert len(set(np.round(cylinder_y, 4).tolist())) == 24


@pytest.mark.slow
def test_clearance_is_world_sdf(world):
    layouts = jax.vmap(world.sample_layout)(jax.random.split(jax.random.PRNGKey(3), 8))
    pts = jax.random.uniform(jax.random.PRNGKey(1), (8, 64, 3), minval=jnp.array([-3.0, -3.0, -1.0]),
                             maxval=jnp.array([3.0, 22.0, 4.0]))
    for grown in (layouts, jax.vmap(lambda l: E.inflate(world, l, 0.25))(layouts)):
        fast, slow = jax.jit(jax.vmap(lambda l, p: (E.clearance(world, l, p), jnp.min(world.sdf(l, p), axis=-1))))(
            grown, pts)
        np.testing.assert_allclose(fast, slow, atol=1e-5)
        assert np.any(np.asarray(slow) > 0.1) and np.any(np.asarray(slow) < -0.1)  # both sides of surfaces


# ----------------------------------------------------------------------------- training


def test_tiny_training_beats_the_mean_frame_on_held_out_layouts(run):
    out, report, lines = run
    assert report["steps"] == 300 and report["frames"] == 300 * 16
    assert report["input_hw"] == [18, 32] and report["latent"] == 16 and report["target"] == "collision"
    err, base = report["held_out_error_frac"], report["mean_frame_error_frac"]
    assert 0 < err < 0.6 * base, report
    assert report["held_out_error_m"] == pytest.approx(err * 20.0)
    assert report["train_error_frac"] < 0.6 * base
    assert report["frames_per_s"] > 0 and report["wall_s"] >= report["train_s"] > 0
    assert json.loads((out / "report.json").read_text()) == report
    png = (out / "reconstructions.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    assert sum("train error" in line for line in lines) == 3  # one line a chunk of 100 steps


def test_checkpoint_round_trip_gives_the_same_latents(run):
    out, report, _ = run
    config, camera, params = E.load(out)
    assert config == TINY and camera == TINY_CAMERA
    meta = E.read_meta(out)
    assert meta["scene"] == "tiny_family" and meta["scene_toml"] == FAMILY
    assert meta["latent"] == 16 and meta["input_hw"] == [18, 32]
    z = jax.jit(E.make_autoencoder(config).encode)(params, E.probe_images(config))
    assert z.shape == (E.PROBE_FRAMES, 16)
    # The report's latents come from the training's process, compiled at another XLA
    # optimisation level (the `run` fixture): the same parameters agree to a few float32 ulps.
    np.testing.assert_allclose(np.asarray(z), np.asarray(report["probe_latents"], np.float32), rtol=1e-5, atol=1e-6)


def test_missing_corrupt_or_mismatched_checkpoints_are_refused_in_one_line(run, tmp_path, capfd):
    out, _, _ = run
    with pytest.raises(E.EncoderCheckpointError, match="nothing: no such encoder checkpoint"):
        E.load(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(E.EncoderCheckpointError, match="holds no finished encoder checkpoint"):
        E.load(tmp_path / "empty")

    bad = tmp_path / "corrupt"
    shutil.copytree(out, bad)
    step = bad / "checkpoint" / "300"
    files = [p for p in (step / "params").rglob("*") if p.is_file() and p.stat().st_size > 64]
    assert files
    for p in files:
        p.write_bytes(b"\0garbage" * 8)
    capfd.readouterr()
    with pytest.raises(E.EncoderCheckpointError) as e:
        E.load(bad)
    msg = str(e.value)
    assert "\n" not in msg and str(step) in msg and "corrupt" in msg
    assert "Traceback" not in capfd.readouterr().err

    wrong = tmp_path / "mismatch"
    shutil.copytree(out, wrong)
    meta_file = wrong / "checkpoint" / "300" / "meta" / "metadata"
    meta = json.loads(meta_file.read_text())
    meta["config"]["latent"] = meta["latent"] = 8  # the saved parameters have 16
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(E.EncoderCheckpointError, match=r"mismatch/checkpoint/300: .*(Dense|shape).*"):
        E.load(wrong)
    meta["latent"] = 9
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(E.EncoderCheckpointError, match="field 'latent' = 9, but the config implies 8"):
        E.load(wrong)
    meta["config"]["target"] = "edges"
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(E.EncoderCheckpointError, match="metadata: config.target = 'edges'"):
        E.load(wrong)
    meta_file.write_text("{not json")
    with pytest.raises(E.EncoderCheckpointError, match="unreadable encoder checkpoint metadata"):
        E.load(wrong)


# ----------------------------------------------------------------------------- command line


@pytest.mark.parametrize("argv, expected", [
    (["train", "--scene", "no/such.toml", "--out", "{tmp}/a"], "no/such.toml: no such scene file"),
    (["train", "--scene", "random", "--out", "{tmp}/a", "--set", "latnt=3"], "unknown field 'latnt' (did you mean latent?)"),
    (["train", "--scene", "random", "--out", "{tmp}/a", "--set", "latent=abc"], "latent = 'abc': expected an integer"),
    (["train", "--scene", "random", "--out", "{tmp}/a", "--set", "camera.height=101"],
     "downsample = 2: expected a divisor of camera.height = 101"),
    (["train", "--scene", "random", "--out", "{tmp}/a", "--set", "camera.hieght=72"], "unknown field 'camera.hieght'"),
    (["train", "--scene", "random", "--out", "{tmp}/a", "--steps", "0"], "steps = 0: expected an integer >= 1"),
    (["train", "--scene", "random", "--out", "{tmp}/a", "--set", "latent"], "--set 'latent': expected FIELD=VALUE"),
    (["train", "--scene", "random"], "the following arguments are required: --out"),
    (["train", "--scene", "random", "--out", "{tmp}/a", "--steps", "x"], "argument --steps: invalid int value: 'x'"),
    (["fly"], "invalid choice: 'fly'"),
])
def test_cli_bad_input_is_one_error_line_and_exit_code_2(argv, expected, tmp_path, capsys):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    with pytest.raises(SystemExit) as e:
        sys.exit(E.main(argv))
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and expected in err, err


def test_cli_refuses_an_output_directory_that_holds_an_encoder(run, capsys):
    out, _, _ = run
    assert E.main(["train", "--scene", "random", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already holds an encoder checkpoint" in err


def test_cli_help_lists_the_fields(capsys):
    for argv in (["--help"], ["train", "--help"]):
        with pytest.raises(SystemExit) as e:
            E.main(argv)
        assert e.value.code == 0
        out = capsys.readouterr().out
        for field in ("camera.height", "latent", "target", "learning_rate", "batch_size", "downsample"):
            assert f"  {field} " in out


def test_cli_bad_scene_exits_2_without_traceback(tmp_path):
    root = pathlib.Path(__file__).parent.parent
    bad = tmp_path / "bad.toml"
    bad.write_text("[corridor]\nlength = 'long'\n")
    p = subprocess.run([sys.executable, "-m", "jaxuav.encoder", "train", "--scene", str(bad), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True, cwd=root, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.count("\n") == 1 and "bad.toml" in p.stderr and "length" in p.stderr, p.stderr


def test_an_agent_trained_on_latents_replays_them_not_frames(run, family):
    """`encoder=PATH`: the env's observation is the state and the frozen encoder's latent of
    the frame it rendered; the replay holds that (under 1 KB a transition), the learner holds
    no encoder parameter, and an update leaves the encoder's latents as they were."""
    from jaxuav import fields as F
    from jaxuav.envs.corridor import CorridorEnv
    from jaxuav.training import config as C
    from jaxuav.training import program as T

    out, _, _ = run
    cfg = C.preset("cpu", scene=str(family), num_drones=2, total_steps=2 * 20, random_steps=8, replay_size=2 * 30,
                   iters_per_chunk=20, demos=0, encoder=str(out), net=dict(mlp_hidden=16),
                   env=dict(obs="multimodal", camera=F.to_dict(TINY_CAMERA), max_steps=40, integrator="Euler"),
                   sac=dict(batch_size=8, n_step=3))
    trainer = T.make_train(cfg)
    assert trainer.eval_env.observation_size == {"state": (10 + TINY.latent,)}
    assert C.derive(cfg).network.image_hw is None  # no CNN: the agent reads vectors
    ts = trainer.init(jax.random.PRNGKey(0))
    obs = ts.replay.data["obs"]
    assert set(obs) == {"state"} and obs["state"].dtype == jnp.float32
    per_transition = sum(x.nbytes for x in jax.tree.leaves(ts.replay.data)) / (ts.replay.capacity * ts.replay.num_drones)
    assert per_transition < 1024, per_transition
    # The latent beside the state is the frozen encoder's code of the frame the camera sees.
    plain = CorridorEnv(sc.load(family), trainer.eval_env.config)
    frames = jax.vmap(plain.observe)(ts.env).obs["image"]
    frozen = E.frozen(out)
    np.testing.assert_allclose(ts.env.obs["state"][:, 10:], jax.vmap(frozen.encode)(frames), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ts.env.obs["state"][:, :10], jax.vmap(plain.observe)(ts.env).obs["state"], atol=1e-6)
    names = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(ts.sac)[0]]
    assert not [n for n in names if "Conv" in n or "cnn" in n.lower()], names
    probe = frames[0]
    before = np.asarray(frozen.encode(probe))
    ts, m = trainer.run_chunk(ts)
    assert float(m["chunk/learning_fraction"]) > 0 and np.isfinite(float(m["train/critic_loss"]))
    np.testing.assert_array_equal(np.asarray(frozen.encode(probe)), before)
    # A frame of another camera than the encoder's is refused before anything compiles.
    with pytest.raises(ValueError, match="trained on 36 x 64 frames"):
        T.make_train(C.override(cfg, ["env.camera.height=72", "env.camera.width=128"]))
    with pytest.raises(ConfigError, match="an encoder reads camera frames"):
        C.override(cfg, ["env.obs=sensor"])


def test_auto_is_the_cache_encoder_trained_once_then_found(family, tmp_path, monkeypatch):
    """`encoder = "auto"`: the first run trains the camera's encoder into the cache (under a
    temporary name, renamed when whole), the next finds it; another camera is another key,
    and a directory without report.json (a run stopped while training) is no encoder."""
    import dataclasses

    from jaxuav.encoder import cache
    from jaxuav.envs.corridor import EnvConfig
    from jaxuav.training.config import TrainConfig

    monkeypatch.setenv("JAXUAV_CACHE_DIR", str(tmp_path))
    tiny = dataclasses.replace(TINY, steps=2, chunk_steps=2, batch_size=2, eval_frames=4)
    said = []
    d, how = cache.cached(TINY_CAMERA, said.append, tiny, family)
    assert how.startswith("trained into the encoder cache in ") and d.parent == tmp_path / "encoders"
    assert (d / "report.json").is_file() and sorted(p.name for p in d.parent.iterdir()) == [d.name, d.name + ".lock"]
    assert said[0].startswith("encoder: none in the cache for this camera (36 x 64); training one on tiny_family.toml")
    assert E.frozen(d).camera == TINY_CAMERA
    assert cache.cached(TINY_CAMERA, said.append, tiny, family) == (d, "found in the encoder cache")
    other = dataclasses.replace(tiny, camera=cam.Camera(height=72, width=128))
    assert cache.key(other, family.read_text()) != d.name
    assert cache.key(dataclasses.replace(tiny, latent=8), family.read_text()) != d.name
    # resolve: the run's config names the directory, so its resume reads this encoder.
    cfg = TrainConfig(encoder="auto", env=EnvConfig(obs="multimodal", camera=TINY_CAMERA))
    resolved = cache.resolve(cfg, said.append, tiny, family)
    assert resolved == dataclasses.replace(cfg, encoder=str(d)) and said[-1] == f"encoder: auto: {d} (found in the encoder cache)"
    assert cache.resolve(resolved, said.append, tiny, family) is resolved
    (d / "report.json").unlink()  # a partial encoder: trained again, into the same place
    d2, how = cache.cached(TINY_CAMERA, said.append, tiny, family)
    assert d2 == d and how.startswith("trained") and (d / "report.json").is_file()
    # While another process holds the key's lock (training it), a run waits, then finds it.
    import fcntl
    import threading

    with open(d.with_name(d.name + ".lock"), "w") as other:
        fcntl.flock(other, fcntl.LOCK_EX)
        (d / "report.json").rename(d / "report.json.held")
        got = []
        waiter = threading.Thread(target=lambda: got.append(cache.cached(TINY_CAMERA, said.append, tiny, family)))
        waiter.start()
        waiter.join(2.0)
        assert waiter.is_alive() and said[-1].startswith("encoder: waiting for another process")
        (d / "report.json.held").rename(d / "report.json")  # the other process's encoder, whole
        fcntl.flock(other, fcntl.LOCK_UN)
    waiter.join(30.0)
    assert got[0][0] == d and got[0][1].startswith("found in the encoder cache after ")


def test_a_run_resolves_auto_before_it_builds_or_records_anything(run, tmp_path, monkeypatch):
    """`training.runner.fit` replaces "auto" by the cache's directory, says so, and builds the
    run from that config (the one config.json records), never from "auto"."""
    import dataclasses

    from jaxuav.encoder import cache
    from jaxuav.training import config as C
    from jaxuav.training import runner

    out, _, _ = run
    monkeypatch.setattr(cache, "cached", lambda camera, log, config=None, scene=cache.SCENE:
                        (out, "found in the encoder cache"))
    built = []

    class Stop(Exception):
        pass

    def make_env(cfg, *a, **k):
        built.append(cfg)
        raise Stop

    monkeypatch.setattr(runner, "make_env", make_env)
    cfg = C.preset("gpu_encoder", num_drones=2, total_steps=100, iters_per_chunk=50)
    said = []
    with pytest.raises(Stop):
        runner.fit(cfg, tmp_path / "r", say=said.append)
    assert built == [dataclasses.replace(cfg, encoder=str(out))]
    assert said == [f"encoder: auto: {out} (found in the encoder cache)"]
    assert not (tmp_path / "r").exists()
    # Seeds in one program look the encoder up once, and every seed's run reads it.
    said.clear()
    built.clear()
    seeds = [dataclasses.replace(cfg, seed=s) for s in (0, 1)]
    with pytest.raises(Stop):
        runner.fit_seeds(seeds, [tmp_path / "s0", tmp_path / "s1"], say=said.append)
    assert said == [f"encoder: auto: {out} (found in the encoder cache)"]
    assert built == [dataclasses.replace(seeds[0], encoder=str(out))]
