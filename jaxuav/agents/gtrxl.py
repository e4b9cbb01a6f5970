"""Gated Transformer-XL (GTrXL) of paper section 3.4 (Parisotto et al. 2019), in Flax Linen.

One set of parameters, three ways to run it:

- ``GTrXL.__call__(x [T, d], first [T]) -> [T, d]`` -- the *window path*, for learning from
  replayed windows. ``first[t]`` True means step t starts an episode: nothing before t is
  attended from t onward.
- ``GTrXL.step(x [d], first [], memory) -> ([d], memory)`` -- the *step path*, for acting one
  decision at a time with a carried ``Memory`` (``init_memory`` makes an empty one).
- ``GTrXL.window_from(x [T, d], first [T], memory) -> [T, d]`` -- the window path after a
  carried ``Memory``: what T calls of the step path from ``memory`` give, in one pass with
  gradients through every step of the window (GTrXL-PPO replays a rollout this way from the
  memory its actor held at the rollout's start; the memory itself stays stop-gradient).
- ``GTrXL.two_stream(x [T, d], xq [T, d], first [T]) -> ([T, d], [T, d])`` -- context stream
  (identical to the window path over ``x``) and query stream: query output t is what the window
  path would give at t if token t were replaced by ``xq[t]`` while tokens < t stay from ``x``
  (XLNet-style two-stream attention). SAC uses it to evaluate Q(s_t, a ~ pi) at every position
  of a replayed window in one pass.

Every layer (paper section 3.4, eqs. 17-19: identity-map reordering, relative attention over
a stop-gradient memory, gating in place of residuals):

    Y'  = RelMHA(LN([SG(M), E]))
    Y   = g_MHA(E, ReLU(Y'))
    E'' = f(LN(Y))                        f = Dense(ff) -> ReLU -> Dense(d)
    E'  = g_MLP(Y, ReLU(E''))

and the GRU gate of eq. 20:

    g(x, y): r = s(W_r y + U_r x), z = s(W_z y + U_z x - b_g),
             h = tanh(W_g y + U_g (r * x)), g = (1 - z) * x + z * h,

with b_g a learnable per-layer, per-gate vector initialised to ``gate_bias_init`` (2): z starts
near s(-2) ~ 0.12, so each layer starts close to the identity.

Attention at position t sees at most the previous ``mem_len`` steps plus itself (a sliding
window) and never crosses an episode start; the window path applies the same window inside a
replayed segment that the step path gets from its memory, so both paths agree for any
sequence length. Positions enter only through Transformer-XL relative attention: sinusoid
R_{t-k} with learned per-head biases u (content) and v (position). The paper's Phase 1-2 also
multiplies the input by an absolute sinusoid; that is left out on purpose: absolute positions
would tie a token's features to where a replayed window happens to start, and the step and
window paths could no longer agree.
"""

from __future__ import annotations

import dataclasses

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxuav.fields import check, static

DTYPES = ("float32", "bfloat16")
# Finite rather than -inf so that a fully masked row (impossible here: a position always sees
# itself) could never turn into NaN.
_MASKED_LOGIT = -1e30


@dataclasses.dataclass(frozen=True)
class GTrXLConfig:
    """The GTrXL's sizes (paper 5.1: d = 48, 4 heads, 4 layers); the `net.gtrxl` section.

    How it is run comes from the rest of the config (`training.config.derive`): the memory
    length eta (`sac.window` for SAC, `ppo.memory` for PPO), the feed-forward width (4 d, the usual Transformer ratio: the
    paper does not give it) and the matmul dtype (`net.dtype`) are the modules' `mem_len`,
    `ff_dim` and `dtype` attributes. Parameters, the residual stream between layers (gate
    outputs, memory), LayerNorm statistics and the attention softmax stay float32 whatever
    the dtype.
    """

    d_model: int = static(48, "token width d (paper 5.1: 48)")
    num_heads: int = static(4, "attention heads (paper 5.1: 4); d_model must be a multiple")
    num_layers: int = static(4, "GTrXL layers (paper 5.1: 4)")
    gate_bias_init: float = static(2.0, "initial GRU gate bias b_g (eq. 20): each layer starts near the identity")
    # Same parameters and numbers either way. On the 2-core CPU the scan saves about 8 s of
    # compile but runs the training chunk about 20% slower (docs/results.md, "Compile times").
    scan_layers: bool = static(False, "run the layers as one lax.scan (compiled once) instead of unrolled")

    def __post_init__(self):
        check(self)

    def problems(self) -> list[str]:
        out = [f"{name} = {getattr(self, name)}: expected >= 1"
               for name in ("d_model", "num_heads", "num_layers") if getattr(self, name) < 1]
        if not out and self.d_model % self.num_heads:
            out.append(f"d_model = {self.d_model}: expected a multiple of num_heads = {self.num_heads}")
        return out

    @property
    def head_dim(self) -> int:
        return self.d_model // self.num_heads


@flax.struct.dataclass
class Memory:
    """Carried state of the step path.

    tokens: [num_layers, mem_len, d_model] -- each layer's *input* over the previous mem_len
        steps, oldest first (the M of eq. 17).
    valid: [mem_len] bool -- slot holds a step of the current episode.
    """

    tokens: jax.Array
    valid: jax.Array


def init_memory(config: GTrXLConfig, mem_len: int) -> Memory:
    """An empty memory (no valid slots) for ``GTrXL.step``; batch it with ``jax.tree.map``.

    Host arrays, constants wherever they are traced: built with jnp outside a trace, each leaf
    would compile a program of its own (0.4 s of a policy's restore on a CPU)."""
    return Memory(
        tokens=np.zeros((config.num_layers, mem_len, config.d_model), np.float32),
        valid=np.zeros((mem_len,), bool),
    )


def sinusoid_embedding(num_positions: int, d_model: int) -> np.ndarray:
    """Transformer-XL relative position table R [num_positions, d_model] for distances 0, 1, ..."""
    inv_freq = 1.0 / (10000.0 ** (np.arange(0, d_model, 2, dtype=np.float64) / d_model))
    angles = np.arange(num_positions, dtype=np.float64)[:, None] * inv_freq[None, :]
    table = np.concatenate([np.sin(angles), np.cos(angles)], axis=-1)
    return table[:, :d_model].astype(np.float32)


def window_mask(first: jax.Array, mem_len: int) -> tuple[jax.Array, np.ndarray]:
    """Attention pattern of the window path.

    Returns (allowed [T, T] bool, dist [T, T] int): query t may attend key k iff
    0 <= t - k <= mem_len and no episode starts in (k, t]; dist = t - k clipped to
    [0, mem_len] (only read where allowed). dist depends on T only, so it stays a constant.
    """
    num_steps = first.shape[0]
    steps = np.arange(num_steps)
    dist = steps[:, None] - steps[None, :]
    in_window = (dist >= 0) & (dist <= mem_len)
    segment = jnp.cumsum(jnp.asarray(first, bool).astype(jnp.int32))
    same_episode = segment[:, None] == segment[None, :]
    return jnp.asarray(in_window) & same_episode, np.clip(dist, 0, mem_len)


def memory_window_mask(first: jax.Array, valid: jax.Array, mem_len: int) -> tuple[jax.Array, np.ndarray]:
    """Attention pattern of ``window_from`` over the keys [memory (mem_len), window (T)].

    Memory slot j (oldest first) lies mem_len - j steps before the window's first step, so
    query t sees it at distance t + mem_len - j: iff that is <= mem_len, the slot is
    ``valid`` and no episode starts in [0, t] (the step path forgets its memory at a
    ``first``). Window keys follow ``window_mask``. Shapes [T, mem_len + T].
    """
    num_steps = first.shape[0]
    win_allowed, win_dist = window_mask(first, mem_len)
    steps, slots = np.arange(num_steps)[:, None], np.arange(mem_len)[None, :]
    mem_dist = steps + mem_len - slots
    no_start = jnp.cumsum(jnp.asarray(first, bool).astype(jnp.int32)) == 0
    mem_allowed = jnp.asarray(mem_dist <= mem_len) & jnp.asarray(valid, bool)[None, :] & no_start[:, None]
    allowed = jnp.concatenate([mem_allowed, win_allowed], axis=1)
    return allowed, np.concatenate([np.clip(mem_dist, 0, mem_len), win_dist], axis=1)


def two_stream_mask(first: jax.Array, mem_len: int) -> tuple[jax.Array, np.ndarray]:
    """Attention pattern over the concatenated tokens [context (T), query (T)].

    Context queries see context keys as in ``window_mask``. Query t sees context keys k < t of
    its window and episode, and its own query token (distance 0), exactly what position t
    would see in the window path with token t substituted. Shapes [2T, 2T].
    """
    num_steps = first.shape[0]
    ctx_allowed, ctx_dist = window_mask(first, mem_len)
    strictly_before = jnp.asarray(ctx_dist > 0)
    eye = np.eye(num_steps, dtype=bool)
    nothing = np.zeros((num_steps, num_steps), bool)
    allowed = jnp.block(
        [[ctx_allowed, jnp.asarray(nothing)], [ctx_allowed & strictly_before, jnp.asarray(eye)]]
    )
    zeros = np.zeros((num_steps, num_steps), ctx_dist.dtype)
    dist = np.block([[ctx_dist, zeros], [ctx_dist, zeros]])
    return allowed, dist


class RelMultiHeadAttention(nn.Module):
    """Transformer-XL relative multi-head attention (RelMHA of paper eq. 17).

    score(t, k) = [(q_t + u) . k_k + (q_t + v) . W_R R_{t-k}] / sqrt(d_head), per head; no
    biases on the projections because u and v play that role in Transformer-XL.
    """

    config: GTrXLConfig
    mem_len: int
    dtype: str = "float32"

    @nn.compact
    def __call__(self, q_in, kv_in, allowed, dist):
        """q_in [Tq, d], kv_in [Tk, d] (both already layer-normed), allowed [Tq, Tk] bool,
        dist [Tq, Tk] int in [0, mem_len] -> [Tq, d]."""
        cfg = self.config
        dtype = jnp.dtype(self.dtype)
        heads, head_dim = cfg.num_heads, cfg.head_dim
        proj = lambda shape, name: nn.DenseGeneral(
            shape, use_bias=False, dtype=dtype, name=name
        )
        query = proj((heads, head_dim), "query")(q_in)
        key = proj((heads, head_dim), "key")(kv_in)
        value = proj((heads, head_dim), "value")(kv_in)
        rel = sinusoid_embedding(self.mem_len + 1, cfg.d_model)
        rel_key = proj((heads, head_dim), "rel_key")(jnp.asarray(rel))
        u = self.param("u", nn.initializers.zeros, (heads, head_dim))
        v = self.param("v", nn.initializers.zeros, (heads, head_dim))

        # Scores accumulate in float32 whatever the compute dtype, so that the softmax sees
        # logits that were never rounded to bfloat16.
        f32 = jnp.float32
        content = jnp.einsum("qhc,khc->hqk", query + u.astype(dtype), key, preferred_element_type=f32)
        # One score per (query, distance) then a constant-index gather: cheaper than
        # projecting R for every (query, key) pair.
        by_distance = jnp.einsum("qhc,phc->hqp", query + v.astype(dtype), rel_key, preferred_element_type=f32)
        position = by_distance[:, np.arange(dist.shape[0])[:, None], dist]
        logits = (content + position) / np.sqrt(head_dim)
        logits = jnp.where(allowed[None], logits, _MASKED_LOGIT)
        weights = jax.nn.softmax(logits, axis=-1).astype(dtype)
        attended = jnp.einsum("hqk,khc->qhc", weights, value)
        return nn.DenseGeneral(
            cfg.d_model, axis=(-2, -1), use_bias=False, dtype=dtype, name="out"
        )(attended)


class GRUGate(nn.Module):
    """GRU-type gate g(x, y) of paper eq. 20 (Parisotto et al. 2019)."""

    config: GTrXLConfig
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x, y):
        cfg = self.config
        d = cfg.d_model
        dtype = jnp.dtype(self.dtype)
        # W_r, W_z, W_g fused into one matmul on y and U_r, U_z into one on x; same parameters
        # as six separate d x d matrices (U_g must act on r * x, so it stays separate).
        dense = lambda features, name: nn.Dense(
            features, use_bias=False, dtype=dtype, name=name
        )
        # Matmuls run in the compute dtype; the gate arithmetic and its output (the residual
        # stream) stay float32 so that bf16 rounding does not pile up across layers and steps.
        w_rzg = dense(3 * d, "w_rzg")(y).astype(jnp.float32)
        u_rz = dense(2 * d, "u_rz")(x).astype(jnp.float32)
        b_g = self.param("b_g", nn.initializers.constant(cfg.gate_bias_init), (d,))
        wr, wz, wg = jnp.split(w_rzg, 3, axis=-1)
        ur, uz = jnp.split(u_rz, 2, axis=-1)
        r = jax.nn.sigmoid(wr + ur)
        z = jax.nn.sigmoid(wz + uz - b_g)
        h = jnp.tanh(wg + dense(d, "u_g")(r * x).astype(jnp.float32))
        return (1.0 - z) * x + z * h


class GTrXLLayer(nn.Module):
    """One GTrXL layer, paper eqs. 17-19 with the gates of eq. 20."""

    config: GTrXLConfig
    mem_len: int
    ff_dim: int
    dtype: str = "float32"

    @nn.compact
    def __call__(self, e, kv, allowed, dist):
        """e [Tq, d] queries' own tokens (the layer input E), kv [Tk, d] raw tokens attended to
        ([SG(M), E] or the two-stream concatenation) -> E' [Tq, d]."""
        cfg = self.config
        dtype = jnp.dtype(self.dtype)
        norm_attn = nn.LayerNorm(dtype=dtype, name="ln_attn")
        y_bar = RelMultiHeadAttention(cfg, self.mem_len, self.dtype, name="attn")(norm_attn(e), norm_attn(kv), allowed, dist)
        y = GRUGate(cfg, self.dtype, name="gate_attn")(e, nn.relu(y_bar))
        hidden = nn.relu(nn.Dense(self.ff_dim, dtype=dtype, name="mlp_in")(
            nn.LayerNorm(dtype=dtype, name="ln_mlp")(y)))
        e_bar = nn.Dense(cfg.d_model, dtype=dtype, name="mlp_out")(hidden)
        return GRUGate(cfg, self.dtype, name="gate_mlp")(y, nn.relu(e_bar))


def _layer_slice(stacked, index: int):
    return jax.tree.map(lambda leaf: leaf[index], stacked)


class GTrXL(nn.Module):
    """Stack of ``num_layers`` GTrXL layers; see the module docstring for the three paths.

    The layers' parameters are stacked along a leading axis (``params['layers']``, each leaf
    [num_layers, ...]; each layer initialised from its own key), so one parameter tree serves
    both ways of running them: unrolled, or with ``config.scan_layers`` as one ``lax.scan``
    over that axis (the layer traced and compiled once, not ``num_layers`` times).

    ``mem_len`` is eta, the steps back each layer attends (paper 5.1: 16); ``ff_dim`` the
    width of each layer's MLP f (eq. 19); ``dtype`` the matmuls' compute dtype.
    """

    config: GTrXLConfig
    mem_len: int = 16
    ff_dim: int = 192
    dtype: str = "float32"

    def setup(self):
        cfg = self.config
        if self.mem_len < 1 or self.ff_dim < 1 or self.dtype not in DTYPES:
            raise ValueError(f"GTrXL(mem_len={self.mem_len}, ff_dim={self.ff_dim}, dtype={self.dtype!r}): expected "
                             f"mem_len and ff_dim >= 1 and a dtype in {DTYPES}")
        self._layer = GTrXLLayer(cfg, self.mem_len, self.ff_dim, self.dtype, parent=None)

        def init_stack(rng):
            e = jnp.zeros((1, cfg.d_model), jnp.float32)
            allowed, dist = jnp.ones((1, 1), bool), np.zeros((1, 1), np.int32)
            init_one = lambda key: self._layer.init(key, e, e, allowed, dist)["params"]
            return jax.vmap(init_one)(jax.random.split(rng, cfg.num_layers))

        if self.is_initializing():
            self.layers = self.param("layers", init_stack)
        else:
            # Read, not `self.param`: flax would check the stack's shapes by tracing
            # `init_stack` (a forward pass of the layer) at every apply. The layers' own
            # parameters are checked by their modules; the stack's depth is checked here.
            self.layers = self.get_variable("params", "layers")
            where = f"GTrXL at {'/'.join(self.scope.path) or 'the root'}"
            if self.layers is None:
                raise ValueError(f"{where}: the parameters hold no 'layers'")
            depths = sorted({leaf.shape[0] for leaf in jax.tree.leaves(self.layers)})
            if depths != [cfg.num_layers]:
                raise ValueError(f"{where}: the parameters stack {depths} layers, num_layers is {cfg.num_layers}")

    def _run(self, params, e, kv, allowed, dist):
        return self._layer.apply({"params": params}, e, kv, allowed, dist)

    def _over_layers(self, body, e, per_layer):
        """``lax.scan(body, e, per_layer)`` over the layer axis, or the same loop unrolled."""
        if self.config.scan_layers:
            return jax.lax.scan(body, e, per_layer)
        # Jitted, the layer is traced once for all of them (they share their shapes), not
        # once each: tracing is most of a warm start. XLA inlines the calls: the same
        # computation as the loop unrolled.
        body = jax.jit(body)
        outs = []
        for index in range(self.config.num_layers):
            e, out = body(e, _layer_slice(per_layer, index))
            outs.append(out)
        # Concatenated, not `jnp.stack`ed: the same array, but jnp.stack is a primitive of its own
        # since JAX 0.10, which ONNX conversion (jax2onnx 0.13, `jaxuav.export`) does not know.
        return e, jax.tree.map(lambda *leaves: jnp.concatenate([x[None] for x in leaves]), *outs)

    def __call__(self, x, first):
        """Window path: x [T, d], first [T] bool -> [T, d]."""
        return self.hidden_states(x, first)[-1]

    def hidden_states(self, x, first):
        """Window path keeping every layer's input and the final output: [num_layers + 1, T, d]."""
        allowed, dist = window_mask(first, self.mem_len)
        e0 = x.astype(jnp.float32)

        def body(e, params):
            out = self._run(params, e, e, allowed, dist)
            return out, out

        _, outs = self._over_layers(body, e0, self.layers)
        return jnp.concatenate([e0[None], outs], axis=0)

    def apply_layer(self, index: int, x, first):
        """Window path through layer ``index`` alone (a diagnostic: identity at init)."""
        allowed, dist = window_mask(first, self.mem_len)
        e = x.astype(jnp.float32)
        return self._run(_layer_slice(self.layers, index), e, e, allowed, dist)

    def step(self, x, first, memory: Memory):
        """Step path: x [d], first scalar bool, memory -> (y [d], new memory).

        A step with ``first`` True forgets the whole memory before attending, so acting matches
        the window path's episode masking.
        """
        valid = memory.valid & ~jnp.asarray(first, bool)
        allowed = jnp.concatenate([valid, jnp.ones((1,), bool)])[None, :]
        dist = np.arange(self.mem_len, -1, -1)[None, :]

        def body(e, layer_in):
            params, tokens = layer_in
            past = jax.lax.stop_gradient(tokens).astype(jnp.float32)
            out = self._run(params, e, jnp.concatenate([past, e], axis=0), allowed, dist)
            return out, jnp.concatenate([past[1:], e], axis=0)

        e, new_tokens = self._over_layers(body, x.astype(jnp.float32)[None, :], (self.layers, memory.tokens))
        new_memory = Memory(
            tokens=new_tokens.astype(memory.tokens.dtype),
            valid=jnp.concatenate([valid[1:], jnp.ones((1,), bool)]),
        )
        return e[0], new_memory

    def window_from(self, x, first, memory: Memory):
        """Window path after ``memory``: x [T, d], first [T] -> [T, d], equal to T steps of
        ``step`` from ``memory`` (each layer attends its stop-gradient memory tokens and the
        window's own inputs, ``memory_window_mask``)."""
        allowed, dist = memory_window_mask(first, memory.valid, self.mem_len)

        def body(e, layer_in):
            params, tokens = layer_in
            past = jax.lax.stop_gradient(tokens).astype(jnp.float32)
            out = self._run(params, e, jnp.concatenate([past, e], axis=0), allowed, dist)
            return out, None

        e, _ = self._over_layers(body, x.astype(jnp.float32), (self.layers, memory.tokens))
        return e

    def two_stream(self, x, xq, first):
        """Two-stream path: context x [T, d], query tokens xq [T, d], first [T] ->
        (context output [T, d] == window path over x, query output [T, d]).

        Both streams run as one sequence of 2T tokens under ``two_stream_mask``, so every
        dense layer is batched once (about 2x the window path's cost).
        """
        num_steps = x.shape[0]
        allowed, dist = two_stream_mask(first, self.mem_len)

        def body(e, params):
            return self._run(params, e, e, allowed, dist), None

        e, _ = self._over_layers(body, jnp.concatenate([x, xq], axis=0).astype(jnp.float32), self.layers)
        return e[:num_steps], e[num_steps:]


__all__ = [
    "GTrXL",
    "GTrXLConfig",
    "GTrXLLayer",
    "GRUGate",
    "Memory",
    "RelMultiHeadAttention",
    "init_memory",
    "memory_window_mask",
    "sinusoid_embedding",
    "two_stream_mask",
    "window_mask",
]
