"""A trained policy as a file that runs without jaxuav: ONNX (jax2onnx, for onnxruntime and
the other ONNX runtimes) or StableHLO (`jax.export`, for JAX or any XLA runtime).

    python -m jaxuav.export runs/env1-gtrxl-sensor-s0 --format onnx     # cli.py
    python -m jaxuav.export runs/env1-gtrxl-sensor-s0 --format stablehlo --out policy.stablehlo

One call of the exported program is one decision of one drone: the deterministic step of
`evaluation.restore.load_policy` with its memory as explicit inputs and outputs, flattened
into named arrays (`signature`). Inputs, in order: the observation's entries, then the
memory's; outputs: the action, then the next memory, in the inputs' order:

    inputs   obs.state f32[10] (obs.image u8[H, W] multimodal), memory.tokens f32[L, M, d],
             memory.valid bool[M] (GTrXL; the MLP has no memory)
    outputs  action f32[3] (m/s, within [-v_max, v_max]), next_memory.tokens, next_memory.valid

A caller starts each episode from the initial memory (zeros: no valid slot) and feeds each
call's next memory to the next. The actor's parameters are constants of the program. Beside
the file, `<file>.json` (`sidecar`) describes the inputs and outputs, the initial memory, the
state's scaling and the action's units.

The layer above evaluation: it imports `evaluation.restore`; nothing imports it.
"""

from __future__ import annotations

import json
import pathlib
import warnings
from typing import Callable

import jax
import jax.numpy as jnp
from jax.extend.core import jaxpr_as_fun
import numpy as np

from jaxuav.evaluation.restore import LoadedPolicy

FORMATS = ("onnx", "stablehlo")
SUFFIX = {"onnx": ".onnx", "stablehlo": ".stablehlo"}

# What each array means, by its leaf's name (the GTrXL's `gtrxl.Memory` fields).
MEANING = {
    "obs.state": "S1 = ([p (m), v (m/s), q (w first)] - state_scaling.offset) / state_scaling.scale, world frame "
                 "(paper eq. 22); with a frozen encoder, its latent of the camera frame follows",
    "obs.image": "the forward depth camera in grayscale, 0 near to 255 at the camera's max range (paper S2)",
    "tokens": "each GTrXL layer's input over the previous steps, oldest first (paper eq. 17's M)",
    "valid": "which of those steps belong to this episode",
    "action": "the velocity command [vx, vy, vz], world frame (paper eq. 24), in the units and bounds of the "
              "sidecar's 'action' (m/s within [-v_max, v_max], or for a run with env.unit_actions [-1, 1], times v_max)",
}


class ExportError(RuntimeError):
    """The policy cannot be exported: a converter that is missing or fails on it."""


def _leaf_name(prefix: str, path) -> str:
    parts = [str(getattr(k, "name", getattr(k, "key", getattr(k, "idx", k)))) for k in path]
    return ".".join([prefix, *parts])


def signature(policy: LoadedPolicy) -> tuple[list[tuple[str, jax.ShapeDtypeStruct]],
                                             list[tuple[str, jax.ShapeDtypeStruct]]]:
    """(inputs, outputs) of the flat step (`flat_step`), each a list of (name, shape/dtype)."""
    obs = [(f"obs.{k}", policy.observation[k]) for k in sorted(policy.observation)]
    flat, _ = jax.tree_util.tree_flatten_with_path(policy.init)
    memory = [(p, jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x))) for p, x in flat]
    action = jax.eval_shape(policy.step, policy.init, dict(policy.observation))[1]
    inputs = obs + [(_leaf_name("memory", p), s) for p, s in memory]
    outputs = [("action", action)] + [(_leaf_name("next_memory", p), s) for p, s in memory]
    return inputs, outputs


def flat_step(policy: LoadedPolicy) -> Callable:
    """`policy.step` on flat arrays: `(*observation, *memory) -> (action, *next memory)`, in
    `signature`'s order."""
    keys = sorted(policy.observation)
    treedef = jax.tree.structure(policy.init)

    def step(*arrays):
        obs = dict(zip(keys, arrays[:len(keys)]))
        memory, action = policy.step(jax.tree.unflatten(treedef, arrays[len(keys):]), obs)
        return (action, *jax.tree.leaves(memory))

    return step


def _fill(x) -> float | bool:
    """The one value every element of an initial memory leaf holds."""
    x = np.asarray(x)
    if x.size and not np.all(x == x.flat[0]):
        raise ExportError("an initial memory that is not one constant per array cannot be described in the sidecar")
    value = x.flat[0] if x.size else 0
    return bool(value) if x.dtype == bool else float(value)


def sidecar(policy: LoadedPolicy, fmt: str, file: pathlib.Path, platforms: tuple[str, ...] | None = None) -> dict:
    """The JSON description written beside an exported file (`platforms`: a StableHLO file's)."""
    inputs, outputs = signature(policy)

    def row(name, s):
        leaf = name.rsplit(".", 1)[-1] if "memory" in name else name
        return {"name": name, "shape": list(s.shape), "dtype": str(s.dtype), "meaning": MEANING.get(leaf, "")}

    names = [n for n, _ in inputs if n.startswith("memory.")]
    spec, cfg = policy.spec, policy.config
    return {
        "format": fmt,
        "file": file.name,
        **({"platforms": list(platforms)} if platforms else {}),
        "checkpoint": str(policy.step_dir),
        "agent": cfg.net.arch,
        "obs": cfg.env.obs,
        "inputs": [row(n, s) for n, s in inputs],
        "outputs": [row(n, s) for n, s in outputs],
        "initial_memory": {n: _fill(x) for n, x in zip(names, jax.tree.leaves(policy.init))},
        "state_scaling": spec["state_scaling"],
        "action": spec["action"],
        "decision_dt": spec["decision_dt"],
        # The velocity commands were learned under the project's PID cascade, with or without
        # its disturbance observer (`env.observer`, s; 0: none): the controller to fly them with.
        "observer": cfg.env.observer,
        "usage": "one call a decision of one drone; start each episode from initial_memory and feed each "
                 "output next_memory.X to the next call's input memory.X",
    }


def to_stablehlo(policy: LoadedPolicy, platforms: tuple[str, ...] = ("cpu",)) -> bytes:
    """The serialized `jax.export` of the flat step (StableHLO inside), for `platforms`; run it
    with `jax.export.deserialize(data).call(*inputs)`."""
    args = [s for _, s in signature(policy)[0]]
    return bytes(jax.export.export(jax.jit(flat_step(policy)), platforms=platforms)(*args).serialize())


def _jax2onnx() -> Callable:
    """jax2onnx's `to_onnx`, with its converters of JAX's primitives registered.

    jax2onnx registers its converters by importing every module of `jax2onnx.plugins` on its
    first conversion: equinox's too, whose examples build and compile modules as they are
    imported (17 of the 18 s on a 2-core CPU), and dm_pix's, which fail to import on JAX 0.10
    (`batching.not_mapped` is gone) and log their tracebacks. The step needs JAX's alone
    (`to_onnx`), so those are imported and the rest marked done; a jax2onnx without these
    internals imports all of them, slower but the same."""
    try:
        # optional (the export extra), and slow to import: only for --format onnx
        from jax2onnx import to_onnx as convert
        from jax2onnx.plugins import plugin_system  # as the line above
    except ImportError as e:
        raise ExportError(f"ONNX export needs jax2onnx ({e}): pip install 'jaxuav[export]'") from None
    if hasattr(plugin_system, "_import_tree") and not getattr(plugin_system, "_already_imported_plugins", True):
        with warnings.catch_warnings():  # its own use of names JAX deprecates (jax.core.DropVar)
            warnings.simplefilter("ignore", DeprecationWarning)
            plugin_system._import_tree(pathlib.Path(plugin_system.__file__).parent / "jax", "jax2onnx.plugins.jax")
        plugin_system._already_imported_plugins = True
    return convert


def _tidy(model):
    """`model` without what onnxruntime warns of as it loads jax2onnx 0.13's GTrXL: constants no
    node reads, and the shapes of intermediate values, some recorded wrong (the runtime infers
    them itself; the inputs' and outputs' shapes are kept)."""
    used = {name for node in model.graph.node for name in node.input}
    kept = [t for t in model.graph.initializer if t.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(kept)
    del model.graph.value_info[:]
    return model


def to_onnx(policy: LoadedPolicy):
    """The flat step as an ONNX ModelProto (jax2onnx), inputs and outputs named as `signature`.

    What is converted is the step's jaxpr, traced first, so that jax2onnx sees JAX's own
    primitives (dot_general, not flax's Dense): jax2onnx 0.13 replaces `nn.Dense` by a Gemm
    that ONNX rejects on the unbatched [10] input (Gemm takes rank 2 alone) and that has no
    vmap rule."""
    convert = _jax2onnx()

    inputs, outputs = signature(policy)
    args = [s for _, s in inputs]
    closed = jax.make_jaxpr(flat_step(policy))(*args)
    try:
        model = convert(jaxpr_as_fun(closed), args, model_name="jaxuav_policy",
                        input_names=[n for n, _ in inputs], output_names=[n for n, _ in outputs])
    except NotImplementedError as e:  # a primitive jax2onnx has no converter for
        raise ExportError(f"jax2onnx cannot convert the {policy.config.net.arch} policy: {e}") from None
    return _tidy(model)


def export(policy: LoadedPolicy, fmt: str, out, platforms: tuple[str, ...] = ("cpu",)) -> tuple[pathlib.Path,
                                                                                             pathlib.Path]:
    """Write `policy` as `fmt` ('onnx', or 'stablehlo' lowered for `platforms`) to `out` and
    its sidecar to `<out>.json`; returns both paths. Each is written whole or not at all."""
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: expected one of {', '.join(FORMATS)}")
    out = pathlib.Path(out)
    if fmt == "onnx":
        data = to_onnx(policy).SerializeToString()
    else:
        data = to_stablehlo(policy, platforms)
    side = out.with_name(out.name + ".json")
    out.parent.mkdir(parents=True, exist_ok=True)
    for path, content in ((out, data), (side, json.dumps(sidecar(policy, fmt, out, platforms if fmt == "stablehlo" else None), indent=1).encode() + b"\n")):
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(content)
        tmp.replace(path)
    return out, side


__all__ = ["FORMATS", "ExportError", "export", "flat_step", "sidecar", "signature", "to_onnx", "to_stablehlo"]
