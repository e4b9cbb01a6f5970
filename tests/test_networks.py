"""Networks of paper 5.1 / Tables 1-2: CNN sizes, parameter counts, API, SAC-shaped gradients."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxuav.agents import networks as N
from jaxuav.agents.gtrxl import GTrXLConfig

# Most of these tests are bound by XLA:CPU compile time; optimisation level 0 compiles about a
# third faster and changes results only at float-rounding level. The CNN's backward passes are
# bound by their run instead, which level 0 doubles: those programs take XLA's default level 2
# (the gradient tests on images: 43 s -> 29 s and 35 s -> 24 s on the 2-core CPU).
_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})
_jit_run = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 2})

# The CNN's smallest accepted image (128 x 128 -> 4 features) keeps CPU tests fast.
SMALL_HW = (N.CNN_MIN_SIDE, N.CNN_MIN_SIDE)
T = 20  # > mem_len = 16, so the sliding window is exercised; one length for every compile.
B = 2
T_GRAD = 5  # gradient tests: B x T_GRAD images keep the CNN backward cheap on CPU
V_MAX = 2.0


def _config(agent, obs, num_layers=None, image_hw=SMALL_HW, **net):
    """The NetworkSpec of `agent` on `obs`: 'sensor' has no image (image_hw None),
    'multimodal' `image_hw`; `num_layers` None is the GTrXL's default depth; `net`: other
    NetworkConfig fields. mem_len, ff_dim and action_dim stay the defaults (16, 4 d = 192, 3)."""
    core = GTrXLConfig() if num_layers is None else GTrXLConfig(num_layers=num_layers)
    return N.NetworkSpec(N.NetworkConfig(arch=agent, gtrxl=core, **net),
                         image_hw=image_hw if obs == "multimodal" else None)


# Compile time on XLA:CPU dominates these tests. The GTrXL core is checked at full depth (4
# layers: step vs window, two-stream, resets, every parameter's gradient, bf16) in
# tests/test_gtrxl.py; here the same checks run on the wiring around it (CNN, encoders, heads,
# twins, step-mode observations) with a one-layer core, and parameter counts use full depth.
SHALLOW = 1


def _obs(key, obs_mode, lead=(T,), hw=SMALL_HW):
    k1, k2 = jax.random.split(key)
    obs = {"state": jax.random.normal(k1, lead + (10,))}
    if obs_mode == "multimodal":
        obs["image"] = jax.random.randint(k2, lead + hw, 0, 256, jnp.int32).astype(jnp.uint8)
    return obs


def _actions(key, lead=(T,)):
    return jax.random.uniform(key, lead + (3,), minval=-V_MAX, maxval=V_MAX)


def _first(resets=(7,), length=T):
    first = np.zeros(length, bool)
    first[0] = True
    first[list(resets)] = True
    return jnp.asarray(first)


def _count(tree):
    return sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(tree))


def _random_like(shapes, seed, ensemble=False):
    """Init-like parameters filled by numpy, with no XLA compile.

    XLA:CPU takes seconds to compile each threefry draw of a real Flax init, so most tests use
    these (same structure and scales: kernels ~ N(0, 1/fan_in), gate biases b_g = 2, layer-norm
    scales near 1); ``test_real_init`` runs the real one.
    """
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        name = jax.tree_util.keystr(path)
        shape = leaf.shape[1:] if ensemble else leaf.shape
        if "['layers']" in name and "['core']" in name:  # GTrXL layers, stacked after any ensemble axis
            return jnp.stack([one(name, shape[1:], leaf.dtype) for _ in range(shape[0])], axis=1 if ensemble else 0)
        return one(name, shape, leaf.dtype)

    def one(name, shape, dtype):
        if name.endswith("['b_g']"):
            value = np.full(shape, 2.0)
        elif name.endswith("['scale']"):
            value = 1.0 + 0.1 * rng.standard_normal(shape)
        elif name.endswith("['kernel']"):
            attn_in = "['attn']" in name and "['out']" not in name
            fan_in = shape[0] if attn_in else int(np.prod(shape[:-1]))
            value = rng.standard_normal(shape) / np.sqrt(fan_in)
        else:
            value = 0.1 * rng.standard_normal(shape)
        if ensemble:
            value = np.stack([value, rng.permutation(value.reshape(-1)).reshape(shape)])
        return jnp.asarray(value, dtype)

    return jax.tree_util.tree_map_with_path(fill, shapes)


@functools.lru_cache(maxsize=None)
def _setup(agent, obs_mode, num_layers=SHALLOW):
    """(nets, actor_params, critic_params) with init-like numpy parameters, once per config."""
    nets = N.make_networks(_config(agent, obs_mode, num_layers=num_layers))
    obs, act = _obs(jax.random.key(0), obs_mode), _actions(jax.random.key(1))
    key = jax.random.key(0)
    actor_shapes = jax.eval_shape(nets.actor_init, key, obs)
    critic_shapes = jax.eval_shape(nets.critic_init, key, obs, act)
    return (
        nets,
        _random_like(actor_shapes, seed=0),
        _random_like(critic_shapes, seed=1, ensemble=True),
    )


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["gtrxl", "mlp"])
def test_real_init(agent):
    nets = N.make_networks(_config(agent, "sensor", num_layers=SHALLOW))
    obs, act = _obs(jax.random.key(0), "sensor"), _actions(jax.random.key(1))
    # unsafe_rbg keys compile far faster on CPU than threefry; the networks take any key type.
    k_actor, k_critic = jax.random.split(jax.random.key(2, impl="unsafe_rbg"))
    # Arrays go in as arguments, never as closure constants (XLA would constant-fold them).
    @_jit
    def init(k_actor, k_critic, obs, act):
        return nets.actor_init(k_actor, obs), nets.critic_init(k_critic, obs, act)

    actor_params, critic_params = init(k_actor, k_critic, obs, act)
    key = jax.random.key(0)
    for params, shapes in [
        (actor_params, jax.eval_shape(nets.actor_init, key, obs)),
        (critic_params, jax.eval_shape(nets.critic_init, key, obs, act)),
    ]:
        assert jax.tree.structure(params) == jax.tree.structure(shapes)
        assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(params))
    gate_biases = [
        leaf
        for path, leaf in jax.tree_util.tree_leaves_with_path(actor_params)
        if jax.tree_util.keystr(path).endswith("['b_g']")
    ]
    # Two gates a layer, each b_g leaf stacked over the layers: [num_layers, d_model].
    assert sum(b.shape[0] for b in gate_biases) == (2 * SHALLOW if agent == "gtrxl" else 0)
    assert all(b.shape[-1] == nets.config.net.gtrxl.d_model for b in gate_biases)
    assert all(np.all(b == 2.0) for b in gate_biases)
    twin_kernel = critic_params["params"]["head"]["kernel"]
    assert twin_kernel.shape[0] == N.NUM_CRITICS
    assert np.abs(twin_kernel[0] - twin_kernel[1]).max() > 0
    q = nets.critic_window(critic_params, obs, act, _first())
    assert q.shape == (N.NUM_CRITICS, T) and np.all(np.isfinite(q))


def test_cnn_gives_72_features_for_144x256():
    cnn = N.CNN(N.NetworkSpec(image_hw=(144, 256)))
    image = jax.ShapeDtypeStruct((144, 256), jnp.uint8)
    variables = jax.eval_shape(cnn.init, jax.random.key(0), image)
    out = jax.eval_shape(cnn.apply, variables, image)
    assert out.shape == (72,)
    assert N.cnn_output_shape(144, 256) == (2, 9, 4)
    assert N.cnn_feature_count(144, 256) == 72


@pytest.mark.parametrize("hw", [(128, 128), (144, 256), (200, 300), (129, 131), (480, 640)])
def test_feature_count_formula_matches_cnn(hw):
    cnn = N.CNN(N.NetworkSpec(image_hw=hw))
    image = jax.ShapeDtypeStruct((3,) + hw, jnp.uint8)
    variables = jax.eval_shape(cnn.init, jax.random.key(0), image)
    assert jax.eval_shape(cnn.apply, variables, image).shape == (3, N.cnn_feature_count(*hw))


def _assert_same_loss_and_gradients(a, b, variables, image, pooled_near_ties=False):
    """Two CNN modules agree on one set of parameters: a loss over their features and its
    gradients with respect to every parameter.

    `pooled_near_ties`: the two compute each conv in a different order of float32 sums, so a
    pool window whose two largest inputs are within an ulp of each other may pick another
    one, and the gradient above that pool then flows through another pixel: measured on an
    AMD EPYC, a few such windows moved the layers above the pools by up to 1.9% of their
    gradient's norm (elementwise 2% of the largest entry), where a wrong convolution moves
    them by its whole size. Those gradients are then compared by their norm to 5%."""

    def loss(module):
        return lambda v: jnp.sum(jnp.sin(module.apply(v, image)))

    (l0, g0), (l1, g1) = (jax.jit(jax.value_and_grad(loss(m)))(variables) for m in (a, b))
    np.testing.assert_allclose(l1, l0, rtol=1e-5)
    for x, y in zip(jax.tree.leaves(g0), jax.tree.leaves(g1)):
        if pooled_near_ties:
            x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
            assert np.linalg.norm(y - x) <= 0.05 * np.linalg.norm(x)
        else:
            np.testing.assert_allclose(y, x, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_chunked_cnn_matches_all_at_once():
    # 2 x 3 images in chunks of 4: two scan steps, the second padded by 2 images.
    hw = (128, 128)
    image = jax.random.randint(jax.random.key(0), (2, 3) + hw, 0, 256).astype(jnp.uint8)
    whole = N.CNN(N.NetworkSpec(N.NetworkConfig(cnn_chunk=0), image_hw=hw))
    chunked = N.CNN(N.NetworkSpec(N.NetworkConfig(cnn_chunk=4), image_hw=hw))
    variables = jax.jit(whole.init)(jax.random.key(1), image)
    assert jax.tree.structure(variables) == jax.tree.structure(jax.eval_shape(chunked.init, jax.random.key(1), image))
    assert jax.eval_shape(chunked.apply, variables, image).shape == (2, 3, 4)
    _assert_same_loss_and_gradients(whole, chunked, variables, image)
    with pytest.raises(ValueError, match="cnn_chunk"):
        N.NetworkConfig(cnn_chunk=-1)


@pytest.mark.slow
def test_patch_conv_matches_lax_conv_values_and_gradients():
    k_x, k_k, k_g = jax.random.split(jax.random.key(0), 3)
    x, kernel = jax.random.normal(k_x, (2, 9, 11, 3)), jax.random.normal(k_k, (3, 3, 3, 5))

    def lax_conv(x, k):
        return jax.lax.conv_general_dilated(x, k, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))

    def patches(x, k):
        return N.patch_conv(x, k, (1, 1), "VALID")

    ref, got = lax_conv(x, kernel), patches(x, kernel)
    assert got.shape == ref.shape == (2, 7, 9, 5)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    # One output by hand: the 3 x 3 x 3 window at (1, 2) of image 1 against output channel 4.
    np.testing.assert_allclose(got[1, 1, 2, 4], jnp.sum(x[1, 1:4, 2:5, :] * kernel[..., 4]), rtol=1e-5)
    g = jax.random.normal(k_g, ref.shape)
    grads = [jax.grad(lambda x, k, f=f: jnp.sum(f(x, k) * g), argnums=(0, 1))(x, kernel) for f in (lax_conv, patches)]
    for a, b in zip(*grads):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="stride 1, VALID"):
        N.patch_conv(x, kernel, (2, 2), "VALID")
    with pytest.raises(ValueError, match="stride 1, VALID"):
        N.patch_conv(x, kernel, (1, 1), "SAME")


@pytest.mark.slow
def test_cnn_with_patch_convs_has_the_same_parameters_values_and_gradients():
    hw = (128, 128)
    image = jax.random.randint(jax.random.key(0), (2, 3) + hw, 0, 256).astype(jnp.uint8)
    xla = N.CNN(N.NetworkSpec(N.NetworkConfig(cnn_chunk=4), image_hw=hw))
    patches = N.CNN(N.NetworkSpec(N.NetworkConfig(cnn_chunk=4, cnn_conv="patches"), image_hw=hw))
    variables = jax.jit(xla.init)(jax.random.key(1), image)
    # A checkpoint of either runs in the other: the same tree of the same shapes.
    assert (jax.tree.map(jnp.shape, variables)
            == jax.tree.map(jnp.shape, jax.eval_shape(patches.init, jax.random.key(1), image)))
    # the features to float32 rounding, the gradients as the helper says
    np.testing.assert_allclose(jax.jit(patches.apply)(variables, image), jax.jit(xla.apply)(variables, image),
                               rtol=1e-5, atol=1e-6)
    _assert_same_loss_and_gradients(xla, patches, variables, image, pooled_near_ties=True)
    with pytest.raises(ValueError, match="cnn_conv"):
        N.NetworkConfig(cnn_conv="fft")


@pytest.mark.slow
@pytest.mark.parametrize("window,hw", [(4, (13, 22)), (3, (9, 14)), (4, (10, 10))])
def test_max_pool_matches_reduce_window_values_and_gradient(window, hw):
    import flax.linen as nn

    x = jax.random.normal(jax.random.PRNGKey(window), (2,) + hw + (3,))  # no ties
    g = jax.random.normal(jax.random.PRNGKey(7), (2, (hw[0] - window) // 2 + 1, (hw[1] - window) // 2 + 1, 3))

    def reference(x):
        return nn.max_pool(x, (window, window), strides=(2, 2), padding="VALID")

    np.testing.assert_array_equal(N.max_pool(x, window), reference(x))
    grad = jax.grad(lambda x: jnp.sum(N.max_pool(x, window) * g))(x)
    np.testing.assert_allclose(grad, jax.grad(lambda x: jnp.sum(reference(x) * g))(x), rtol=1e-6, atol=1e-7)
    # At a tie the gradient is shared, not duplicated: a constant map passes sum(g) on in total.
    flat = jax.grad(lambda x: jnp.sum(N.max_pool(x, window) * g))(jnp.ones_like(x))
    np.testing.assert_allclose(jnp.sum(flat), jnp.sum(g), rtol=1e-5)


def test_too_small_image_is_a_clear_error():
    assert N.CNN_MIN_SIDE == 128 and N.cnn_feature_count(128, 128) == 4
    for hw in [(127, 256), (144, 127), (36, 64)]:
        with pytest.raises(ValueError, match=">= 128"):
            N.cnn_feature_count(*hw)
        with pytest.raises(ValueError, match=">= 128"):
            N.NetworkSpec(image_hw=hw)
    # A sensor-only spec has no image (image_hw None): there is no image size to check.
    assert not N.NetworkSpec(image_hw=None).multimodal


def test_bad_config_and_obs_are_clear_errors():
    with pytest.raises(ValueError, match="arch"):
        N.NetworkConfig(arch="lstm")
    # The observation mode is no longer the networks' (it is `env.obs`, checked in
    # tests/test_env.py; a network is multimodal when its NetworkSpec has an image_hw).
    with pytest.raises(ValueError, match="dtype"):
        N.NetworkConfig(dtype="float16")
    nets = N.make_networks(_config("gtrxl", "multimodal"))
    with pytest.raises(ValueError, match="'image'"):
        jax.eval_shape(nets.actor_init, jax.random.key(0), _obs(jax.random.key(0), "sensor"))
    wrong = _obs(jax.random.key(0), "multimodal", hw=(144, 256))
    with pytest.raises(ValueError, match="image_hw"):
        jax.eval_shape(nets.actor_init, jax.random.key(0), wrong)


# Hand counts, d = 48, 4 heads, ff = 192, 4 layers, A = 3, state 10, hidden 256:
#   GTrXL layer: RelMHA q, k, v, W_R, out 5 * 48*48 = 11520, u, v 2 * 48 = 96 -> 11616;
#     2 GRU gates 2 * (6 * 48*48 + 48) = 27744; 2 LayerNorms 2 * 96 = 192;
#     MLP 48*192 + 192 + 192*48 + 48 = 18672 -> 58224 per layer, 232896 for 4.
#   CNN: 160 + 4640 + 9248 + 4624 + 1160 + 292 = 20124 (3*3*c_in*c_out + c_out per conv).
#   GTrXL actor, multimodal: CNN 20124 + state FC 528 + FC 120->48 5808 + 232896 + head 294
#     = 259650; sensor: 528 + FC 48->48 2352 + 232896 + 294 = 236070.
#   GTrXL critic (one twin), multimodal: 20124 + state FC 264 + action FC 96 + 5808 + 232896
#     + head 49 = 259237, twins 518474; sensor: FC 13->48 672 + 2352 + 232896 + 49 = 235969,
#     twins 471938.
#   MLP actor: in->256, 3 x 256->256 (65792 each), 256->6 (1542): sensor 2816 + 197376 + 1542
#     = 201734; multimodal (in 72 + 10) 21248 + 197376 + 1542 + 20124 = 240290.
#   MLP critic: in->256, 2 x 256->256, 256->1 (257): sensor (in 13) 3584 + 131584 + 257
#     = 135425, twins 270850; multimodal (in 85) 22016 + 131584 + 257 + 20124 = 173981,
#     twins 347962.
EXPECTED_COUNTS = {
    ("gtrxl", "multimodal"): (259650, 518474),
    ("gtrxl", "sensor"): (236070, 471938),
    ("mlp", "multimodal"): (240290, 347962),
    ("mlp", "sensor"): (201734, 270850),
}


@pytest.mark.parametrize("agent,obs_mode", sorted(EXPECTED_COUNTS))
def test_parameter_counts(agent, obs_mode):
    nets = N.make_networks(_config(agent, obs_mode, image_hw=(144, 256)))
    obs = {"state": jax.ShapeDtypeStruct((T, 10), jnp.float32)}
    if obs_mode == "multimodal":
        obs["image"] = jax.ShapeDtypeStruct((T, 144, 256), jnp.uint8)
    act = jax.ShapeDtypeStruct((T, 3), jnp.float32)
    actor = _count(jax.eval_shape(nets.actor_init, jax.random.key(0), obs))
    critic = _count(jax.eval_shape(nets.critic_init, jax.random.key(0), obs, act))
    print(f"{agent:5s} {obs_mode:10s} actor {actor:7d}  twin critics {critic:7d}")
    assert (actor, critic) == EXPECTED_COUNTS[(agent, obs_mode)]


def _step_and_window(nets, params, obs, first):
    @_jit
    def run(params, obs, first):
        window = nets.actor_window(params, obs, first)

        def body(memory, inputs):
            out, memory = nets.actor_step(params, *inputs, memory)
            return memory, out

        steps = jax.lax.scan(body, nets.actor_init_memory(), (obs, first))[1]
        return window, steps

    return run(params, obs, first)


@pytest.mark.parametrize("agent", ["gtrxl", "mlp"])
def test_actor_step_matches_window(agent):
    nets, actor_params, _ = _setup(agent, "multimodal")
    obs = _obs(jax.random.key(3), "multimodal")
    (mean_w, log_std_w), (mean_s, log_std_s) = _step_and_window(nets, actor_params, obs, _first())
    assert mean_w.shape == log_std_w.shape == (T, 3)
    err = max(float(np.abs(mean_w - mean_s).max()), float(np.abs(log_std_w - log_std_s).max()))
    print(f"{agent}: max |step - window| = {err:.2e}")
    assert err < 1e-5
    cfg = nets.config.net
    assert np.all(log_std_w >= cfg.log_std_min) and np.all(log_std_w <= cfg.log_std_max)


def test_critic_two_stream_matches_naive_substitution():
    nets, _, critic_params = _setup("gtrxl", "multimodal")
    length = 8  # the naive reference runs the window once per position
    obs = _obs(jax.random.key(4), "multimodal", lead=(length,))
    act = _actions(jax.random.key(5), lead=(length,))
    policy_act = _actions(jax.random.key(6), lead=(length,))
    first = _first((3, 5), length)
    two_stream = _jit(nets.critic_two_stream)(critic_params, obs, act, policy_act, first)
    # Plain jit: this one is run-bound (length CNN passes), not compile-bound.
    window = jax.jit(nets.critic_window)
    naive = jnp.stack(
        [
            window(critic_params, obs, act.at[t].set(policy_act[t]), first)[:, t]
            for t in range(length)
        ],
        axis=1,
    )
    assert two_stream.shape == naive.shape == (2, length)
    err = float(np.abs(two_stream - naive).max())
    print(f"critic: max |two_stream - naive| = {err:.2e}")
    assert err < 1e-5
    # The two twins are independent parameter sets.
    assert np.abs(two_stream[0] - two_stream[1]).max() > 1e-4


def _sac_shaped_grads(nets, actor_params, critic_params, obs_mode):
    obs = _obs(jax.random.key(7), obs_mode, lead=(B, T_GRAD))
    act = _actions(jax.random.key(8), lead=(B, T_GRAD))
    first = jnp.stack([_first((3,), T_GRAD), _first((), T_GRAD)])
    targets = jax.random.normal(jax.random.key(9), (B, 2, T_GRAD))
    keys = jax.random.split(jax.random.key(10), B)

    def actor_loss(actor_params, critic_params, obs, act, first, keys):
        mean, log_std = jax.vmap(nets.actor_window, in_axes=(None, 0, 0))(actor_params, obs, first)
        assert mean.shape == (B, T_GRAD, 3)
        policy_act, log_prob = jax.vmap(nets.sample_action, in_axes=(0, 0, 0, None))(
            keys, mean, log_std, V_MAX
        )
        q = jax.vmap(nets.critic_two_stream, in_axes=(None, 0, 0, 0, 0))(
            critic_params, obs, act, policy_act, first
        )
        return jnp.mean(0.2 * log_prob - q.min(axis=1))

    def critic_loss(critic_params, obs, act, first, targets):
        q = jax.vmap(nets.critic_window, in_axes=(None, 0, 0, 0))(critic_params, obs, act, first)
        assert q.shape == (B, 2, T_GRAD)
        return jnp.mean((q - targets) ** 2)

    @(_jit_run if obs_mode == "multimodal" else _jit)
    def grads(actor_params, critic_params, obs, act, first, keys, targets):
        return (
            jax.grad(actor_loss)(actor_params, critic_params, obs, act, first, keys),
            jax.grad(critic_loss)(critic_params, obs, act, first, targets),
        )

    return grads(actor_params, critic_params, obs, act, first, keys, targets)


def _dead_leaves(grads):
    return [
        jax.tree_util.keystr(path)
        for path, g in jax.tree_util.tree_leaves_with_path(grads)
        if not np.any(np.asarray(g) != 0)
    ]


# ('mlp', 'multimodal') is left out to save a CNN-backward compile: its CNN is the module checked
# under ('gtrxl', 'multimodal') and its dense layers are checked under ('mlp', 'sensor').
@pytest.mark.parametrize(
    "agent,obs_mode", [("gtrxl", "multimodal"), ("gtrxl", "sensor"), ("mlp", "sensor")]
)
@pytest.mark.slow
def test_every_parameter_gets_a_gradient(agent, obs_mode):
    nets, actor_params, critic_params = _setup(agent, obs_mode)
    actor_grads, critic_grads = _sac_shaped_grads(nets, actor_params, critic_params, obs_mode)
    assert not _dead_leaves(actor_grads), _dead_leaves(actor_grads)
    # Both twins: each member of the ensemble axis must be live on its own.
    for twin in range(N.NUM_CRITICS):
        member = jax.tree.map(lambda g: g[twin], critic_grads)
        assert not _dead_leaves(member), (twin, _dead_leaves(member))


def _cnn_parent(agent, tree):
    """The dict that holds a critic's own CNN ('cnn') in its parameters or gradients."""
    return tree["params"]["obs_encoder"] if agent == "gtrxl" else tree["params"]


def _with_cnn_in_each_twin(agent, shared):
    """Separate-CNN twin parameters equal to ``shared`` ({'cnn', 'twin'}): the one CNN's
    parameters copied into both twins, where each twin's own CNN lives."""
    cnn = jax.tree.map(lambda x: jnp.stack([x] * N.NUM_CRITICS), shared["cnn"]["params"])
    twin = jax.tree.map(lambda x: x, shared["twin"])
    _cnn_parent(agent, twin)["cnn"] = cnn
    return twin


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["gtrxl", "mlp"])
def test_shared_critic_cnn_equals_twins_with_equal_cnns(agent):
    shared_nets = N.make_networks(_config(agent, "multimodal", num_layers=SHALLOW, share_critic_cnn=True))
    own_nets, _, _ = _setup(agent, "multimodal")
    obs, act = _obs(jax.random.key(0), "multimodal", lead=(T_GRAD,)), _actions(jax.random.key(1), lead=(T_GRAD,))
    policy_act, first = _actions(jax.random.key(2), lead=(T_GRAD,)), _first((3,), T_GRAD)
    shapes = jax.eval_shape(shared_nets.critic_init, jax.random.key(0), obs, act)
    assert set(shapes) == {"cnn", "twin"}
    assert not [p for p, _ in jax.tree_util.tree_leaves_with_path(shapes["twin"]) if "cnn" in jax.tree_util.keystr(p)]
    assert all(leaf.shape[0] == N.NUM_CRITICS for leaf in jax.tree.leaves(shapes["twin"]))
    shared = {"cnn": _random_like(shapes["cnn"], seed=3), "twin": _random_like(shapes["twin"], seed=1, ensemble=True)}
    own = _with_cnn_in_each_twin(agent, shared)
    assert jax.tree.structure(own) == jax.tree.structure(
        jax.eval_shape(own_nets.critic_init, jax.random.key(0), obs, act))
    # The CNN's own parameter count, once instead of twice.
    assert _count(own) - _count(shared) == _count(shared["cnn"])

    def q_sum(nets, params):
        return jnp.sum(nets.critic_window(params, obs, act, first)) + jnp.sum(
            jnp.sin(nets.critic_two_stream(params, obs, act, policy_act, first)))

    assert jax.eval_shape(shared_nets.critic_window, shared, obs, act, first).shape == (N.NUM_CRITICS, T_GRAD)
    q_shared, g_shared = _jit_run(jax.value_and_grad(lambda p: q_sum(shared_nets, p)))(shared)
    q_own, g_own = _jit_run(jax.value_and_grad(lambda p: q_sum(own_nets, p)))(own)
    np.testing.assert_allclose(q_shared, q_own, rtol=1e-5)
    # The shared CNN learns from both twins: its gradient is the sum of the two own CNNs'.
    own_cnn = _cnn_parent(agent, g_own)["cnn"]
    for a, b in zip(jax.tree.leaves(g_shared["cnn"]["params"]), jax.tree.leaves(own_cnn)):
        np.testing.assert_allclose(a, b[0] + b[1], rtol=1e-4, atol=1e-6)
    assert float(jnp.max(jnp.abs(jax.tree.leaves(g_shared["cnn"])[0]))) > 0
    rest = jax.tree.map(lambda x: x, g_own)
    del _cnn_parent(agent, rest)["cnn"]
    assert jax.tree.structure(rest) == jax.tree.structure(g_shared["twin"])
    for a, b in zip(jax.tree.leaves(g_shared["twin"]), jax.tree.leaves(rest)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="share_critic_cnn"):
        _config(agent, "sensor", share_critic_cnn=True)


def test_batched_acting_with_memory():
    nets, actor_params, _ = _setup("gtrxl", "sensor")
    drones = 5
    memory = jax.tree.map(
        lambda m: jnp.broadcast_to(m, (drones,) + m.shape), nets.actor_init_memory()
    )
    obs = _obs(jax.random.key(11), "sensor", lead=(drones,))
    first = jnp.array([True, False, True, False, False])
    step = _jit(jax.vmap(nets.actor_step, in_axes=(None, 0, 0, 0)))
    (mean, log_std), memory = step(actor_params, obs, first, memory)
    assert mean.shape == log_std.shape == (drones, 3)
    assert memory.tokens.shape == (drones, SHALLOW, 16, 48)
    assert memory.valid.shape == (drones, 16)
    action = nets.deterministic_action(mean, V_MAX)
    assert action.shape == (drones, 3) and np.all(np.abs(action) <= V_MAX)


def test_mlp_memory_is_empty_and_two_stream_is_q_of_policy_action():
    nets, _, critic_params = _setup("mlp", "sensor")
    assert nets.actor_init_memory() == ()
    obs = _obs(jax.random.key(12), "sensor")
    act, policy_act = _actions(jax.random.key(13)), _actions(jax.random.key(14))
    first = _first()
    np.testing.assert_allclose(
        nets.critic_two_stream(critic_params, obs, act, policy_act, first),
        nets.critic_window(critic_params, obs, policy_act, first),
        atol=1e-6,
    )


def test_bfloat16_runs_and_keeps_step_vs_window():
    nets32, actor_params, _ = _setup("gtrxl", "multimodal")
    nets16 = N.make_networks(_config("gtrxl", "multimodal", num_layers=SHALLOW, dtype="bfloat16"))
    obs = _obs(jax.random.key(3), "multimodal")
    first = _first()
    # Parameters are float32 in both configs, so the same parameters serve.
    (mean_w, log_std_w), (mean_s, _) = _step_and_window(nets16, actor_params, obs, first)
    assert mean_w.dtype == log_std_w.dtype == jnp.float32
    assert np.all(np.isfinite(mean_w)) and np.all(np.isfinite(log_std_w))
    step_err = float(np.abs(mean_w - mean_s).max())
    mean32, _ = _jit(nets32.actor_window)(actor_params, obs, first)
    vs_f32 = float(np.abs(mean_w - mean32).max())
    print(f"bf16: max |step - window| = {step_err:.2e}, max |bf16 - f32| = {vs_f32:.2e}")
    assert step_err < 1e-2
    assert vs_f32 < 0.1


@pytest.mark.parametrize("agent", ["gtrxl", "mlp"])
def test_bfloat16_heads_keep_float32_precision(agent):
    """With dtype bfloat16 the Q and Gaussian heads still compute in float32: a bfloat16 head
    gave float32-typed values of 8 significant bits (every one equal to its bfloat16 rounding)."""
    _, actor_params, critic_params = _setup(agent, "sensor")
    nets16 = N.make_networks(_config(agent, "sensor", num_layers=SHALLOW, dtype="bfloat16"))
    obs, act, first = _obs(jax.random.key(3), "sensor"), _actions(jax.random.key(4)), _first()
    q = np.asarray(_jit(nets16.critic_window)(critic_params, obs, act, first))
    mean, log_std = (np.asarray(x) for x in _jit(nets16.actor_window)(actor_params, obs, first))
    for x in (q, mean, log_std):
        assert x.dtype == np.float32
        as_bf16 = np.asarray(jnp.asarray(x).astype(jnp.bfloat16).astype(jnp.float32))
        assert np.mean(x != as_bf16) > 0.5


def test_sample_action_log_prob_includes_tanh_and_scale_jacobian():
    key = jax.random.key(15)
    mean = jnp.array([[0.3, -1.0, 2.0], [0.0, 0.5, -0.2]])
    log_std = jnp.array([[-1.0, 0.0, 0.5], [-2.0, -0.5, 0.0]])
    v_max = jnp.array([2.0, 2.0, 1.0])
    action, log_prob = N.sample_action(key, mean, log_std, v_max)
    assert action.shape == (2, 3) and log_prob.shape == (2,)
    assert np.all(np.abs(action) <= v_max)
    # Same draw by hand, in float64: density of u, minus log |da/du| with da/du = v_max (1 - tanh(u)^2).
    # (1 - tanh(u)^2 in float32 loses digits where tanh nears 1; float64 keeps them at these u.)
    eps = np.asarray(jax.random.normal(key, mean.shape), np.float64)
    mu, sd, vm = (np.asarray(x, np.float64) for x in (mean, jnp.exp(log_std), v_max))
    u = mu + sd * eps
    log_normal = -0.5 * eps**2 - np.log(sd) - 0.5 * np.log(2.0 * np.pi)
    expected = np.sum(log_normal - np.log(vm * (1.0 - np.tanh(u) ** 2)), axis=-1)
    np.testing.assert_allclose(action, vm * np.tanh(u), rtol=1e-6)
    np.testing.assert_allclose(log_prob, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(N.deterministic_action(mean, v_max), v_max * jnp.tanh(mean))


def test_sampled_log_prob_is_a_normalised_density():
    # 1-D change of variables: pi(a) = N(atanh(a / v_max)) / (v_max (1 - (a / v_max)^2)).
    v_max, mean, log_std = 2.0, 0.4, -0.3

    def log_density(a):
        u = jnp.arctanh(a / v_max)
        return jax.scipy.stats.norm.logpdf(u, mean, np.exp(log_std)) - jnp.log(
            v_max * (1.0 - (a / v_max) ** 2)
        )

    grid = jnp.linspace(-v_max, v_max, 200001)[1:-1]
    assert abs(float(jnp.trapezoid(jnp.exp(log_density(grid)), grid)) - 1.0) < 1e-3
    action, log_prob = N.sample_action(
        jax.random.key(16), jnp.full((1000, 1), mean), jnp.full((1000, 1), log_std), v_max
    )
    inside = np.abs(np.asarray(action[:, 0])) < 0.99 * v_max
    np.testing.assert_allclose(
        log_prob[inside], log_density(action[inside, 0]), rtol=1e-4, atol=1e-4
    )


def test_layer_norm_critic_matches_a_hand_computed_forward_pass():
    """MLP critic with `critic_layer_norm`: Dense -> LayerNorm (eps 1e-6, learned scale and
    bias) -> ReLU, three times, then the head, recomputed in numpy from its parameters."""
    spec = _config("mlp", "sensor", mlp_hidden=8, critic_layer_norm=True)
    nets = N.make_networks(spec)
    obs, act = _obs(jax.random.key(0), "sensor"), _actions(jax.random.key(1))
    shapes = jax.eval_shape(nets.critic_init, jax.random.key(0), obs, act)
    params = _random_like(shapes, seed=3, ensemble=True)
    q = np.asarray(nets.critic_window(params, obs, act, _first()))  # [2, T]
    p = jax.tree.map(np.asarray, params)["params"]
    assert {"fc_0_norm", "fc_1_norm", "fc_2_norm"} <= set(p)
    for twin in range(2):
        x = np.concatenate([np.asarray(obs["state"]), np.asarray(act)], -1).astype(np.float64)
        for i in range(3):
            h = x @ p[f"fc_{i}"]["kernel"][twin] + p[f"fc_{i}"]["bias"][twin]
            norm = p[f"fc_{i}_norm"]
            h = (h - h.mean(-1, keepdims=True)) / np.sqrt(h.var(-1, keepdims=True) + 1e-6)
            x = np.maximum(h * norm["scale"][twin] + norm["bias"][twin], 0.0)
        want = (x @ p["head"]["kernel"][twin] + p["head"]["bias"][twin])[:, 0]
        np.testing.assert_allclose(q[twin], want, rtol=2e-5, atol=2e-5)
    # Off (the default), the critics hold Table 2's parameters and nothing else.
    plain = N.make_networks(_config("mlp", "sensor", mlp_hidden=8))
    names = set(jax.eval_shape(plain.critic_init, jax.random.key(0), obs, act)["params"])
    assert names == {"fc_0", "fc_1", "fc_2", "head"}


def test_layer_norm_gtrxl_critic_normalises_its_tokens_and_head_input():
    spec = _config("gtrxl", "sensor", num_layers=SHALLOW, critic_layer_norm=True)
    nets = N.make_networks(spec)
    obs, act = _obs(jax.random.key(0), "sensor"), _actions(jax.random.key(1))
    params = _random_like(jax.eval_shape(nets.critic_init, jax.random.key(0), obs, act), seed=4, ensemble=True)
    assert "head_norm" in params["params"]
    token = jax.tree.map(lambda x: np.asarray(x[0]), params["params"]["token"])  # twin 0
    got = N.CriticToken(spec).apply({"params": token}, obs["state"], act)
    x = np.concatenate([np.asarray(obs["state"]), np.asarray(act)], -1).astype(np.float64)
    for name in ("fc_1", "fc_2"):
        h = x @ token[name]["kernel"] + token[name]["bias"]
        h = (h - h.mean(-1, keepdims=True)) / np.sqrt(h.var(-1, keepdims=True) + 1e-6)
        x = np.tanh(h * token[f"{name}_norm"]["scale"] + token[f"{name}_norm"]["bias"])
    np.testing.assert_allclose(got, x, rtol=1e-5, atol=1e-5)
    assert nets.critic_window(params, obs, act, _first()).shape == (2, T)


@pytest.mark.parametrize("agent", ["gtrxl"])  # the MLP's: tests/test_sac.py, learning from it
def test_a_privileged_critic_reads_the_privileged_vector_alone(agent):
    """net.critic_obs = 'privileged': the twins (and PPO's V) are the sensor-only networks of
    obs['privileged'] (no CNN among their parameters, the same values as those networks on
    it), blind to the image and the actor's state; the actor keeps its CNN."""
    spec = _config(agent, "multimodal", num_layers=SHALLOW, critic_obs="privileged")
    nets = N.make_networks(spec)
    obs = {**_obs(jax.random.key(0), "multimodal"), "privileged": jax.random.normal(jax.random.key(2), (T, 64))}
    act = _actions(jax.random.key(1))
    critic = _random_like(jax.eval_shape(nets.critic_init, jax.random.key(0), obs, act), seed=1, ensemble=True)
    actor_shapes = jax.eval_shape(nets.actor_init, jax.random.key(0), obs)
    assert "cnn" in str(jax.tree_util.tree_structure(actor_shapes))
    assert "cnn" not in str(jax.tree_util.tree_structure(critic))
    sensor = N.make_networks(_config(agent, "sensor", num_layers=SHALLOW))
    as_state = {"state": obs["privileged"]}
    assert jax.tree.map(jnp.shape, critic) == jax.tree.map(
        jnp.shape, jax.eval_shape(sensor.critic_init, jax.random.key(0), as_state, act))
    first = _first()
    q = _jit(nets.critic_window)(critic, obs, act, first)
    np.testing.assert_array_equal(q, _jit(sensor.critic_window)(critic, as_state, act, first))
    other = {**_obs(jax.random.key(5), "multimodal"), "privileged": obs["privileged"]}
    np.testing.assert_array_equal(q, _jit(nets.critic_window)(critic, other, act, first))
    moved = {**obs, "privileged": obs["privileged"] + 1.0}
    assert not np.allclose(q, _jit(nets.critic_window)(critic, moved, act, first))
    vnet, vsensor = N.make_value_network(spec), N.make_value_network(_config(agent, "sensor", num_layers=SHALLOW))
    value = _random_like(jax.eval_shape(vnet.init, jax.random.key(0), obs), seed=3)
    np.testing.assert_array_equal(_jit(vnet.window)(value, obs, first), _jit(vsensor.window)(value, as_state, first))
    with pytest.raises(ValueError, match="critic_obs = 'privileged' needs a 'privileged' entry"):
        nets.critic_window(critic, {k: v for k, v in obs.items() if k != "privileged"}, act, first)


def test_a_privileged_critic_refuses_a_shared_cnn():
    with pytest.raises(Exception, match="critic_obs = 'privileged' with share_critic_cnn = true"):
        N.NetworkConfig(critic_obs="privileged", share_critic_cnn=True)
    with pytest.raises(Exception, match="critic_obs = 'image': expected 'actor' or 'privileged'"):
        N.NetworkConfig(critic_obs="image")
