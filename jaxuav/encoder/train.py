"""Training the depth encoder on frames rendered on the device, its checkpoint and `load`.

    report = train("scenes/random.toml", EncoderConfig(), "runs/encoder")
    config, camera, params = load("runs/encoder")
    z = make_autoencoder(config).encode(params, obs["image"])

`train` runs `config.steps` Adam steps (optax) as jitted `lax.scan`s of `chunk_steps` steps
(one program, compiled once: steps past the end of the last chunk are skipped by a
`lax.cond`), each step rendering `batch_size` fresh frames (`data.make_frames`) from the
step's own key; no dataset exists on the host. The loss is the mean absolute error between
the decoder's output and the target, both in [0, 1] units of 1 - depth / max_range, so the
error in metres is the loss times `camera.max_range`.

Keys. From PRNGKey(seed): fold 0 is the parameters' key, fold 1 the training frames' (step
i's batch from fold i of it), fold 2 the held-out frames', fold 3 the frames the mean-frame
baseline is averaged over. Held-out layouts and poses thus come from keys the training never
draws (for a scene without ranges the layout is the same, only the poses are new).

The output directory holds:

    checkpoint/<steps>/params, meta   orbax: the parameters; JSON metadata (the EncoderConfig, the
                                      camera section, the scene's name and TOML text, latent and
                                      input sizes, the held-out errors)
    report.json                       errors (train, held-out, mean-frame baseline; metres and
                                      fractions of the range), steps, wall time, frames/s, and the
                                      latents of `probe_images` (a check of a loaded copy)
    reconstructions.png               held-out frames, targets and reconstructions, a row each

`load` restores against the shapes the saved config implies, so a missing, corrupt or
mismatched checkpoint is refused with one `EncoderCheckpointError` line naming its path.
"""

from __future__ import annotations

import json
import pathlib
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from jaxuav import fields as F
from jaxuav.encoder.data import make_frames
from jaxuav.encoder.model import EncoderConfig, FrozenEncoder, make_autoencoder
from jaxuav.orbax_logs import failed_reads_muted, quiet_read_only
from jaxuav.sim import scene as sc
from jaxuav.sim.camera import Camera

FORMAT = "jaxuav.encoder"
FORMAT_VERSION = 1
PROBE_FRAMES = 4  # noise frames whose latents report.json keeps: a loaded encoder gives them again
FIGURE_FRAMES = 6


class EncoderCheckpointError(ValueError):
    """An encoder checkpoint is missing, corrupt or does not match its own metadata."""


# ----------------------------------------------------------------------------- program


def _keys(seed: int):
    root = jax.random.PRNGKey(seed)
    return {name: jax.random.fold_in(root, i) for i, name in enumerate(("init", "train", "held_out", "baseline"))}


def probe_images(config: EncoderConfig) -> np.ndarray:
    """PROBE_FRAMES uint8 noise frames [n, H, W] from `config.seed` (numpy, no program to
    compile): report.json keeps their latents, which any copy of the parameters reproduces."""
    H, W = config.camera.shape
    return np.random.default_rng(config.seed).integers(0, 256, (PROBE_FRAMES, H, W), dtype=np.uint8)


def held_out_keys(config: EncoderConfig):
    """The keys [eval_frames] of the held-out frames (`data.make_frames`), one a frame."""
    return jax.random.split(_keys(config.seed)["held_out"], config.eval_frames)


def make_trainer(world: sc.World, config: EncoderConfig):
    """(init() -> (params, opt_state), chunk(params, opt_state, start) -> (params, opt_state,
    losses [chunk_steps]), evaluate(params) -> dict): pure functions, jit them at the top.
    `losses` is NaN at the steps skipped past `config.steps`."""
    ae = make_autoencoder(config)
    frames = make_frames(world, config)
    opt = optax.adam(config.learning_rate)
    keys = _keys(config.seed)
    B, n_steps = config.batch_size, config.steps

    def init():
        params = ae.init(keys["init"])
        return params, opt.init(params)

    def loss_fn(params, batch):
        y = ae.reconstruct(params, batch.image)
        return jnp.mean(jnp.abs(y - ae.preprocess(batch.target)))

    def update(carry, i):
        params, opt_state = carry
        batch = frames(jax.random.split(jax.random.fold_in(keys["train"], i), B))
        loss, grads = jax.value_and_grad(loss_fn)(params, batch)
        updates, opt_state = opt.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), loss

    def step(carry, i):
        return jax.lax.cond(i < n_steps, update, lambda c, _: (c, jnp.float32(jnp.nan)), carry, i)

    def chunk(params, opt_state, start):
        idx = start + jnp.arange(config.chunk_steps)
        (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), idx)
        return params, opt_state, losses

    def evaluate(params):
        n = config.eval_frames
        # One batch of both sets: one rendering program to compile, not two.
        both = frames(jnp.concatenate([held_out_keys(config), jax.random.split(keys["baseline"], n)]))
        held, base = jax.tree.map(lambda x: x[:n], both), jax.tree.map(lambda x: x[n:], both)
        target = ae.preprocess(held.target)
        z = ae.encode(params, held.image)
        y = ae.decode(params, z)
        mean_frame = jnp.mean(ae.preprocess(base.target), axis=0)
        near = target > 0.75  # within a quarter of the range
        err = jnp.abs(y - target)
        return {
            "held_out": jnp.mean(err),
            "held_out_near": jnp.sum(jnp.where(near, err, 0.0)) / jnp.maximum(jnp.sum(near), 1),
            "mean_frame": jnp.mean(jnp.abs(mean_frame - target)),
            "figure": (ae.preprocess(held.image)[:FIGURE_FRAMES], target[:FIGURE_FRAMES], y[:FIGURE_FRAMES]),
        }

    return init, chunk, evaluate


def fit(world: sc.World, config: EncoderConfig, log: Callable = print):
    """(params, report, figure images) of a training run on `world` (see the module docstring)."""
    init, chunk, evaluate = make_trainer(world, config)
    t0 = time.perf_counter()
    params, opt_state = jax.jit(init)()
    chunk_jit = jax.jit(chunk, donate_argnums=(0, 1))
    compiled = chunk_jit.lower(params, opt_state, jnp.int32(0)).compile()
    compile_s = time.perf_counter() - t0
    n_chunks = -(-config.steps // config.chunk_steps)
    R = config.camera.max_range
    log(f"encoder: {config.steps} steps of {config.batch_size} frames ({config.camera.height} x "
        f"{config.camera.width} -> {config.input_hw[0]} x {config.input_hw[1]}, target {config.target}) on "
        f"{jax.default_backend()}; compiled in {compile_s:.1f} s")
    t1 = time.perf_counter()
    losses = None
    for c in range(n_chunks):
        params, opt_state, losses = compiled(params, opt_state, jnp.int32(c * config.chunk_steps))
        losses = np.asarray(losses)
        done = min((c + 1) * config.chunk_steps, config.steps)
        if not np.all(np.isfinite(losses[: done - c * config.chunk_steps])):
            raise FloatingPointError(f"encoder: the loss is not finite by step {done}")
        log(f"  step {done:>7d}  train error {np.nanmean(losses) * R:.3f} m "
            f"({np.nanmean(losses):.4f} of the range)  {time.perf_counter() - t1:.1f} s")
    train_s = time.perf_counter() - t1
    ev = jax.device_get(jax.jit(evaluate)(params))
    # Encoded on their own, as a user of `load` would encode them: the same program on the
    # same images must give these latents bit for bit from the saved parameters.
    probe = jax.jit(make_autoencoder(config).encode)(params, probe_images(config))
    train_err = float(np.nanmean(losses))
    report = {
        "scene": world.scene.name,
        "target": config.target,
        "steps": config.steps,
        "batch_size": config.batch_size,
        "frames": config.steps * config.batch_size,
        "camera_hw": list(config.camera.shape),
        "input_hw": list(config.input_hw),
        "latent": config.latent,
        "max_range_m": R,
        "train_error_m": train_err * R,
        "train_error_frac": train_err,
        "held_out_frames": config.eval_frames,
        "held_out_error_m": float(ev["held_out"]) * R,
        "held_out_error_frac": float(ev["held_out"]),
        "held_out_near_error_m": float(ev["held_out_near"]) * R,
        "mean_frame_error_m": float(ev["mean_frame"]) * R,
        "mean_frame_error_frac": float(ev["mean_frame"]),
        "compile_s": compile_s,
        "train_s": train_s,
        "wall_s": time.perf_counter() - t0,
        "frames_per_s": config.steps * config.batch_size / train_s,
        "backend": jax.default_backend(),
        "device": jax.devices()[0].device_kind,
        "probe_latents": np.asarray(probe, np.float64).tolist(),
    }
    log(f"  held-out error {report['held_out_error_m']:.3f} m ({report['held_out_error_frac']:.4f} of the range; "
        f"predicting the mean frame: {report['mean_frame_error_m']:.3f} m); "
        f"{report['frames_per_s']:.0f} frames/s")
    return params, report, ev["figure"]


def _world_and_text(scene, scene_text: str | None, radius: float):
    if isinstance(scene, sc.World):
        if scene.drone_radius != radius:
            raise ValueError(f"train: the world is compiled for a drone of radius {scene.drone_radius:g} m, "
                             f"the config's drone_radius is {radius:g} m")
        return scene, scene_text if scene_text is not None else sc.read_text(scene.scene.path)
    if isinstance(scene, sc.Scene):
        text = scene_text if scene_text is not None else sc.read_text(scene.path)
    else:
        scene, text = sc.load_with_text(scene, drone_radius=radius)
    return sc.compile(scene, drone_radius=radius), text


def train(scene, config: EncoderConfig, out_dir, log: Callable = print, *, scene_text: str | None = None) -> dict:
    """Train an encoder on `scene` (a path, a name in scenes/, a `Scene` or a compiled `World`
    of the config's drone radius; its TOML text is `scene_text` or read from its path) and write the checkpoint, report.json and
    reconstructions.png into `out_dir`; returns the report. Refuses an `out_dir` that already
    holds a checkpoint."""
    out = pathlib.Path(out_dir)
    if (out / "checkpoint").exists():
        raise ValueError(f"{out}: already holds an encoder checkpoint; give another output directory")
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: is a file, not a directory")
    world, text = _world_and_text(scene, scene_text, config.drone_radius)
    params, report, figure = fit(world, config, log)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": F.to_dict(config),
            "camera": F.to_dict(config.camera), "scene": world.scene.name, "scene_toml": text,
            "latent": config.latent, "input_hw": list(config.input_hw),
            "held_out_error_m": report["held_out_error_m"]}
    save(out, params, meta, config.steps)
    reconstruction_figure(*figure, config, out / "reconstructions.png")
    # Last: a directory with report.json holds a whole encoder (the cache relies on it).
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    log(f"wrote {out / 'checkpoint'}, {out / 'report.json'}, {out / 'reconstructions.png'}")
    return report


def reconstruction_figure(images, targets, recons, config: EncoderConfig, path) -> None:
    """Rows: the frames as the encoder reads them, the targets, the reconstructions (Agg)."""
    n = len(images)
    H, W = config.input_hw
    fig = Figure(figsize=(2.2 * n, 2.2 * 3 * H / W + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, n, squeeze=False)
    rows = (("frame", images), (f"target ({config.target})", targets), ("reconstruction", recons))
    for r, (label, imgs) in enumerate(rows):
        for j in range(n):
            ax = axes[r][j]
            ax.imshow(np.asarray(imgs[j]), cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel(label, fontsize=8)
    fig.suptitle(f"held-out frames (near bright; 1 = 0 m, 0 = {config.camera.max_range:g} m)", fontsize=9)
    fig.savefig(path, dpi=100)


# ----------------------------------------------------------------------------- checkpoint


def _manager(d: pathlib.Path, read_only: bool = False):
    options = ocp.CheckpointManagerOptions(read_only=read_only, create=not read_only)
    with quiet_read_only():
        return ocp.CheckpointManager(d, item_names=("params", "meta"), options=options)


def save(out_dir, params, meta: dict, step: int) -> pathlib.Path:
    """Write `params` and the JSON `meta` as `out_dir/checkpoint/<step>`; returns that path."""
    d = pathlib.Path(out_dir).absolute() / "checkpoint"
    mgr = _manager(d)
    try:
        mgr.save(step, args=ocp.args.Composite(params=ocp.args.StandardSave(jax.device_get(params)),
                                               meta=ocp.args.JsonSave(meta)))
        mgr.wait_until_finished()
    finally:
        mgr.close()
    return d / str(step)


def _step_dir(path) -> pathlib.Path:
    """The checkpoint step directory for an output directory, its checkpoint/ or a step dir."""
    p = pathlib.Path(path).absolute()
    if not p.exists():
        raise EncoderCheckpointError(f"{path}: no such encoder checkpoint or output directory")
    if (p / "checkpoint").is_dir():
        p = p / "checkpoint"
    if (p / "meta").is_dir() and (p / "params").is_dir():
        return p
    steps = sorted(int(c.name) for c in p.iterdir() if c.is_dir() and c.name.isdigit()) if p.is_dir() else []
    for s in steps[::-1]:
        if (p / str(s) / "meta").is_dir() and (p / str(s) / "params").is_dir():
            return p / str(s)
    raise EncoderCheckpointError(f"{path}: holds no finished encoder checkpoint (no checkpoint/<step>/params and meta)")


def read_meta(path) -> dict:
    """The JSON metadata of an encoder checkpoint (config, camera, scene and its TOML, sizes)."""
    step = _step_dir(path)
    file = step / "meta" / "metadata"
    try:
        meta = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise EncoderCheckpointError(f"{file}: unreadable encoder checkpoint metadata ({type(e).__name__}: {e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise EncoderCheckpointError(f"{file}: not an encoder checkpoint's metadata (no \"format\": \"{FORMAT}\")")
    if meta.get("format_version") != FORMAT_VERSION:
        raise EncoderCheckpointError(f"{file}: format version {meta.get('format_version')!r}, expected {FORMAT_VERSION}")
    return meta


def load(path) -> tuple[EncoderConfig, Camera, dict]:
    """(EncoderConfig, camera section, params) of an encoder checkpoint (an output directory of
    `train`, its checkpoint/ or a step directory). The parameters are restored against the
    shapes the saved config implies; anything missing, unreadable or not matching its own
    metadata raises one `EncoderCheckpointError` line naming the path and the problem."""
    step = _step_dir(path)
    meta = read_meta(step)
    file = step / "meta" / "metadata"
    try:
        config = F.build(EncoderConfig, meta.get("config"), "config.")
        camera = F.build(Camera, meta.get("camera"), "camera.")
    except F.ConfigError as e:
        raise EncoderCheckpointError(f"{file}: {'; '.join(e.problems)}") from None
    if camera != config.camera:
        raise EncoderCheckpointError(f"{file}: field 'camera' differs from the config's camera section")
    for key, want in (("latent", config.latent), ("input_hw", list(config.input_hw))):
        if meta.get(key) != want:
            raise EncoderCheckpointError(f"{file}: field {key!r} = {meta.get(key)!r}, but the config implies {want!r}")
    ae = make_autoencoder(config)
    abstract = jax.eval_shape(ae.init, jax.random.PRNGKey(0))
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), abstract)
    failure = None
    with quiet_read_only(), failed_reads_muted() as muted:
        mgr = _manager(step.parent, read_only=True)
        try:
            restored = mgr.restore(int(step.name), args=ocp.args.Composite(params=ocp.args.StandardRestore(target)))
        except Exception as e:  # orbax raises many types; every one means the checkpoint cannot be used
            failure = " ".join(f"{type(e).__name__}: {e}".split(" See full TensorStore details")[0].split())[:300]
        finally:
            mgr.close()
        if failure is not None:
            muted.drain()
    if failure is not None:
        raise EncoderCheckpointError(f"{step}: encoder checkpoint is corrupt or does not match its config: {failure}")
    params = restored["params"]
    flat_t = {jax.tree_util.keystr(p): x for p, x in jax.tree_util.tree_flatten_with_path(target)[0]}
    flat_r = {jax.tree_util.keystr(p): x for p, x in jax.tree_util.tree_flatten_with_path(params)[0]}
    if set(flat_t) != set(flat_r):
        raise EncoderCheckpointError(f"{step}: the parameters' structure differs from what its config implies")
    for k, x in flat_t.items():
        y = flat_r[k]
        if tuple(y.shape) != tuple(x.shape) or y.dtype != x.dtype:
            raise EncoderCheckpointError(f"{step}: params{k} is {tuple(y.shape)} {y.dtype}, the config implies "
                                         f"{tuple(x.shape)} {x.dtype}")
    return config, camera, params


def frozen(path) -> FrozenEncoder:
    """The encoder of a checkpoint (`load`) with its parameters fixed, for an environment to
    encode its frames with (`envs.CorridorEnv(encoder=...)`)."""
    step = _step_dir(path)
    config, _, params = load(step)
    return FrozenEncoder(config, params, str(step))
