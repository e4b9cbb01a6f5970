"""GTrXL (paper 3.4, eqs. 17-20): masks, causality, step vs window, resets, two-stream, init."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxuav.agents import gtrxl, networks
from jaxuav.fields import ConfigError

# These tests are bound by XLA:CPU compile time; optimisation level 0 compiles about a third
# faster and changes results only at float-rounding level.
_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})

CFG = gtrxl.GTrXLConfig()
# mem_len, ff_dim and dtype are the module's attributes now (no longer GTrXLConfig fields);
# these are the sizes the tests always ran at: eta = 16, ff = 4 d = 192, float32.
MEM_LEN = 16
FF_DIM = 4 * CFG.d_model


def _model(config=CFG, dtype="float32"):
    return gtrxl.GTrXL(config, mem_len=MEM_LEN, ff_dim=FF_DIM, dtype=dtype)


MODEL = _model()


def _tokens(key, num_steps, d=CFG.d_model):
    # GTrXL inputs come out of a tanh layer in the networks, so keep them in (-1, 1).
    return jnp.tanh(jax.random.normal(key, (num_steps, d)))


def _first(num_steps, resets=()):
    first = np.zeros(num_steps, bool)
    first[0] = True
    first[list(resets)] = True
    return jnp.asarray(first)


# One long window length for most tests so that each jitted path compiles once.
LONG = 40


@pytest.fixture(scope="module")
def params():
    # unsafe_rbg: XLA:CPU compiles its draws far faster than threefry's; any key type works.
    key = jax.random.key(0, impl="unsafe_rbg")
    return _jit(MODEL.init)(key, _tokens(jax.random.key(1), 8), _first(8))


@pytest.fixture(scope="module")
def window_fn():
    return _jit(lambda p, x, f: MODEL.apply(p, x, f))


@pytest.fixture(scope="module")
def scan_steps_fn():
    @_jit
    def run(p, x, first):
        def body(memory, inputs):
            y, memory = MODEL.apply(p, *inputs, memory, method="step")
            return memory, y

        return jax.lax.scan(body, gtrxl.init_memory(CFG, MEM_LEN), (x, first))[1]

    return run


def test_config_validation():
    with pytest.raises(ConfigError, match="d_model"):
        gtrxl.GTrXLConfig(d_model=50, num_heads=4)
    # The compute dtype and the memory length are no longer GTrXLConfig's: they are checked
    # where they are configured now, the `net` section and the NetworkSpec the modules read.
    with pytest.raises(ValueError, match="dtype"):
        networks.NetworkConfig(dtype="float16")
    with pytest.raises(ValueError, match="mem_len"):
        networks.NetworkSpec(mem_len=0)


def test_window_mask_small_example():
    allowed, dist = gtrxl.window_mask(jnp.array([True, False, False, True, False]), mem_len=1)
    expected = np.array(
        [
            [1, 0, 0, 0, 0],
            [1, 1, 0, 0, 0],
            [0, 1, 1, 0, 0],
            [0, 0, 0, 1, 0],
            [0, 0, 0, 1, 1],
        ],
        bool,
    )
    np.testing.assert_array_equal(np.asarray(allowed), expected)
    assert dist[4, 3] == 1 and dist[4, 4] == 0 and dist.max() == 1


def test_shapes_and_memory(params, window_fn):
    x = _tokens(jax.random.key(2), LONG)
    assert window_fn(params, x, _first(LONG)).shape == (LONG, CFG.d_model)
    memory = gtrxl.init_memory(CFG, MEM_LEN)
    assert memory.tokens.shape == (CFG.num_layers, MEM_LEN, CFG.d_model)
    assert memory.valid.shape == (MEM_LEN,) and not memory.valid.any()
    step = _jit(lambda p, x, f, m: MODEL.apply(p, x, f, m, method="step"))
    y, memory = step(params, x[0], True, memory)
    assert y.shape == (CFG.d_model,)
    assert memory.valid.tolist() == [False] * (MEM_LEN - 1) + [True]
    np.testing.assert_allclose(memory.tokens[0, -1], x[0], atol=1e-7)


def test_causality(params, window_fn):
    num_steps, t = LONG, 9
    x = _tokens(jax.random.key(3), num_steps)
    changed = x.at[t + 1 :].set(_tokens(jax.random.key(4), num_steps - t - 1))
    first = _first(num_steps, resets=(15,))
    out, out_changed = window_fn(params, x, first), window_fn(params, changed, first)
    np.testing.assert_allclose(out[: t + 1], out_changed[: t + 1], atol=1e-6)
    assert np.abs(out[t + 1 :] - out_changed[t + 1 :]).max() > 1e-3


@pytest.mark.parametrize("num_steps", [5, LONG])
@pytest.mark.parametrize("resets", [(), (3, 11, 30)])
def test_step_matches_window(params, window_fn, scan_steps_fn, num_steps, resets):
    resets = tuple(r for r in resets if r < num_steps)
    x = _tokens(jax.random.key(5), num_steps)
    first = _first(num_steps, resets)
    window = window_fn(params, x, first)
    steps = scan_steps_fn(params, x, first)
    err = float(np.abs(window - steps).max())
    print(f"T={num_steps} resets={resets}: max |step - window| = {err:.2e}")
    assert err < 1e-5


def test_step_matches_window_without_leading_reset(params, window_fn, scan_steps_fn):
    # A replayed window may start mid-episode: it then sees nothing before its first step,
    # which is what the step path sees from a fresh memory.
    x = _tokens(jax.random.key(6), LONG)
    first = jnp.zeros(LONG, bool)
    np.testing.assert_allclose(window_fn(params, x, first), scan_steps_fn(params, x, first), atol=1e-5)


def test_reset_masking(params, window_fn, scan_steps_fn):
    num_steps, k = LONG, 12
    x = _tokens(jax.random.key(7), num_steps)
    other = x.at[:k].set(_tokens(jax.random.key(8), k))
    first = _first(num_steps, resets=(k,))
    for fn in (window_fn, scan_steps_fn):
        out, out_other = fn(params, x, first), fn(params, other, first)
        np.testing.assert_allclose(out[k:], out_other[k:], atol=1e-6)
        assert np.abs(out[:k] - out_other[:k]).max() > 1e-3


def test_each_layer_sees_at_most_mem_len_steps_back(params):
    num_steps, t = LONG, 35
    x = _tokens(jax.random.key(9), num_steps)
    first = _first(num_steps)
    old = t - MEM_LEN
    other = x.at[:old].set(_tokens(jax.random.key(10), old))
    layer = _jit(
        lambda p, x, f: MODEL.apply(p, 0, x, f, method="apply_layer")
    )
    out, out_other = layer(params, x, first), layer(params, other, first)
    np.testing.assert_allclose(out[t], out_other[t], atol=1e-6)
    step_back = x.at[old].set(-x[old])
    assert np.abs(layer(params, step_back, first)[t] - out[t]).max() > 1e-5


@pytest.mark.parametrize("resets", [(), (4, 9)])
def test_two_stream_matches_naive_substitution(params, window_fn, resets):
    num_steps = 14
    x = _tokens(jax.random.key(11), num_steps)
    xq = _tokens(jax.random.key(12), num_steps)
    first = _first(num_steps, resets)
    context, query = _jit(lambda p, x, xq, f: MODEL.apply(p, x, xq, f, method="two_stream"))(
        params, x, xq, first
    )
    naive = jnp.stack(
        [window_fn(params, x.at[t].set(xq[t]), first)[t] for t in range(num_steps)]
    )
    err = float(np.abs(query - naive).max())
    print(f"resets={resets}: max |two_stream - naive| = {err:.2e}")
    assert err < 1e-5
    np.testing.assert_allclose(context, window_fn(params, x, first), atol=1e-5)


def test_identity_at_init(params):
    """Gate bias b_g = 2 keeps every layer near the identity at init (Parisotto et al. 2019)."""
    x = jax.vmap(lambda k: _tokens(k, 16))(jax.random.split(jax.random.key(13), 8))
    first = _first(16)
    no_bias = jax.tree_util.tree_map_with_path(
        lambda path, leaf: jnp.zeros_like(leaf) if "b_g" in jax.tree_util.keystr(path) else leaf,
        params,
    )

    @_jit
    def relative_changes(p, x, first):
        changes = []
        for index in range(CFG.num_layers):
            out = jax.vmap(lambda w: MODEL.apply(p, index, w, first, method="apply_layer"))(x)
            changes.append(jnp.linalg.norm(out - x) / jnp.linalg.norm(x))
        return jnp.stack(changes)

    with_bias = relative_changes(params, x, first)
    without = relative_changes(no_bias, x, first)
    for index in range(CFG.num_layers):
        print(
            f"layer {index}: ||out-in||/||in|| = {float(with_bias[index]):.3f} (b_g=2) "
            f"vs {float(without[index]):.3f} (b_g=0)"
        )
    assert np.all(with_bias < 0.5 * without)
    assert np.all(with_bias < 0.4)


def test_vmap_and_gradients(params):
    x = jax.vmap(lambda k: _tokens(k, 10))(jax.random.split(jax.random.key(14), 3))
    first = jnp.stack([_first(10), _first(10, (5,)), jnp.zeros(10, bool)])

    def loss(p):
        return jnp.mean(jax.vmap(lambda w, f: MODEL.apply(p, w, f))(x, first) ** 2)

    grads = _jit(jax.grad(loss))(params)
    dead = [
        jax.tree_util.keystr(path)
        for path, g in jax.tree_util.tree_leaves_with_path(grads)
        if not np.any(np.asarray(g))
    ]
    assert not dead, dead


def test_bfloat16_step_matches_window(params):
    model = _model(dtype="bfloat16")
    x = _tokens(jax.random.key(15), 20)
    first = _first(20, (7,))
    p = params  # parameters are float32 whatever the compute dtype
    window = _jit(model.apply)(p, x, first)
    assert window.dtype == jnp.float32

    def run_steps(p, x, first):
        def body(memory, inputs):
            y, memory = model.apply(p, *inputs, memory, method="step")
            return memory, y

        return jax.lax.scan(body, gtrxl.init_memory(CFG, MEM_LEN), (x, first))[1]

    steps = _jit(run_steps)(p, x, first)
    err = float(np.abs(window.astype(np.float32) - steps.astype(np.float32)).max())
    print(f"bf16 max |step - window| = {err:.2e}")
    assert err < 1e-2


def _equations(jaxpr):
    """Every equation of a jaxpr and of the jaxprs nested in it (pjit, scan, remat)."""
    for eqn in jaxpr.eqns:
        yield eqn
        for value in eqn.params.values():
            for sub in value if isinstance(value, (list, tuple)) else [value]:
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    yield from _equations(inner)


def test_bfloat16_attention_scores_accumulate_in_float32(params):
    """The content and position scores of every layer (two products each) take bfloat16
    operands and give float32, so the softmax's logits are never rounded to bfloat16."""
    x, first = _tokens(jax.random.key(16), 8), _first(8)
    jaxpr = jax.make_jaxpr(_model(dtype="bfloat16").apply)(params, x, first).jaxpr
    mixed = [eqn for eqn in _equations(jaxpr) if eqn.primitive.name == "dot_general"
             and all(v.aval.dtype == jnp.bfloat16 for v in eqn.invars) and eqn.outvars[0].aval.dtype == jnp.float32]
    assert len(mixed) == 2 * CFG.num_layers


def test_unrolled_layers_match_scanned(params):
    """scan_layers runs the same stacked parameters as one lax.scan instead of a Python loop:
    same numbers on the window, step and two-stream paths."""
    models = {scan: _model(gtrxl.GTrXLConfig(scan_layers=scan)) for scan in (False, True)}
    num_steps = 12
    x, xq = _tokens(jax.random.key(20), num_steps), _tokens(jax.random.key(21), num_steps)
    first = _first(num_steps, resets=(5,))
    memory = gtrxl.init_memory(CFG, MEM_LEN)
    memory = memory.replace(tokens=jax.random.normal(jax.random.key(22), memory.tokens.shape),
                            valid=jnp.arange(MEM_LEN) >= 6)

    @functools.partial(_jit, static_argnums=1)
    def paths(p, scan: bool):
        model = models[scan]
        window = model.apply(p, x, first)
        step, new_memory = model.apply(p, x[0], False, memory, method="step")
        context, query = model.apply(p, x, xq, first, method="two_stream")
        return window, step, new_memory.tokens, context, query

    unrolled_out, scanned_out = paths(params, False), paths(params, True)
    for a, b in zip(unrolled_out, scanned_out):
        np.testing.assert_allclose(a, b, atol=1e-6)
    assert float(np.abs(scanned_out[2] - memory.tokens).max()) > 1e-3  # the memory did move


def test_unrolled_layers_are_traced_once_for_all_of_them(params, monkeypatch):
    """The unrolled stack runs its layers through one jitted body: each path traces the layer
    once, not num_layers times (tracing is most of a warm start), with the same numbers as
    the layer applied by hand in a Python loop."""
    calls = []

    def counted(self, *a, original=gtrxl.GTrXLLayer.__call__):
        calls.append(1)
        return original(self, *a)

    num_steps = 6
    x, first = _tokens(jax.random.key(30), num_steps), _first(num_steps, resets=(3,))
    monkeypatch.setattr(gtrxl.GTrXLLayer, "__call__", counted)
    window = MODEL.apply(params, x, first)
    assert CFG.num_layers == 4 and len(calls) == 1
    layer = gtrxl.GTrXLLayer(CFG, MEM_LEN, FF_DIM)
    allowed, dist = gtrxl.window_mask(first, MEM_LEN)
    e = x.astype(jnp.float32)
    for index in range(CFG.num_layers):
        e = layer.apply({"params": jax.tree.map(lambda leaf: leaf[index], params["params"]["layers"])},
                        e, e, allowed, dist)
    np.testing.assert_allclose(window, e, atol=1e-6)


@pytest.mark.parametrize("depth", [3, 5])
def test_a_stack_of_another_depth_is_refused_at_apply(params, depth):
    """Applying reads the layer stack without flax's initialiser check, so the stack's depth
    is checked itself: a stack of another depth than num_layers is refused by name."""
    layers = params["params"]["layers"]
    other = jax.tree.map(lambda leaf: jnp.concatenate([leaf] * 2)[:depth], layers)
    x, first = _tokens(jax.random.key(31), 4), _first(4)
    with pytest.raises(ValueError, match=f"stack \\[{depth}\\] layers, num_layers is 4"):
        MODEL.apply({"params": {**params["params"], "layers": other}}, x, first)
