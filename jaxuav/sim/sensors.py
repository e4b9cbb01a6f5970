"""Sensor models: a real depth camera's noise and holes, state-estimate noise, latency.

    noise = SensorNoise(depth_noise=0.05, dropout=0.01, obs_latency=1)   # the `env.sensors` section
    depth = noisy_depth(key, depth, noise, camera.max_range)   # before `camera.to_grayscale`
    p, v, q = noisy_state(key, p, v, q, noise)                 # the state estimate S1 is built from
    buf = delay_line(x, k); out, buf = delay(buf, x)           # x from k decisions ago

Depth (applied to the ray-cast range, before the grayscale conversion, so the uint8 image
and an encoder's latent both see it), in this order:
  * range noise, Gaussian with std sigma(d) = depth_noise (d / 5 m)^2: the quadratic growth
    of a stereo camera's depth error (Delta z = z^2 Delta d / (f b) for a disparity error
    Delta d; time-of-flight cameras grow similarly at range), `depth_noise` being sigma at
    5 m. Pixels with no return (at max_range) stay at max_range;
  * quantisation to multiples of `depth_quantum` m (a sensor's range resolution);
  * missing pixels: each pixel with probability `dropout`, and those on a depth edge (a
    4-neighbour `edge_jump` m nearer or farther, where stereo matching and ToF mixed pixels
    fail) with probability `edge_dropout` (or `dropout`, if larger). A missing pixel reads
    max_range, what the camera already returns where no surface is (grayscale 0);
  * the result clipped to [0, max_range].
State: p + N(0, pos_noise^2), v + N(0, vel_noise^2) per axis, q turned by a small rotation
of N(0, att_noise^2) rad per body axis: the estimate the observation's S1 is built from (the
physics and the camera's pose are the true ones).
Latency: the policy sees the observation of `obs_latency` decisions ago, and its action
reaches the PID `action_latency` decisions after it was chosen, each through a delay line
of that many decisions held in the episode's state.

Each random draw takes one drone's key (vmap over drones): different per drone, the same
for the same key. Everything is zero by default (`active` False): the env then draws
nothing and keeps no delay line, so its program is the one without sensor models.

A frame's random numbers (`pixel_bits`) cost a few integer operations a pixel, not threefry's
~115 per 32-bit word (20 rounds on two words, one call per word in jax's partitionable mode):
threefry draws a 64-bit seed (s0, s1) from the frame's key, once a frame, and pixel i
(row-major) gets the 32 bits lowbias32(lowbias32(i ^ s0) ^ s1), lowbias32 being C. Wellons'
integer hash (a bijection of uint32 with near-ideal avalanche). A frame's pixels thus have
distinct inputs, and two frames (two drones, two steps) share inner inputs (i ^ s0 = j ^ s0')
only where s0 ^ s0' is below the pixel count's power of two (2^16 at 144 x 256: a chance of
2^-16 a pair), and then differ by the outer key s1. The low 16 bits give the range noise's
N(0, 1) by its inverse CDF at (k + 1/2) / 2^16 (65,536 equiprobable levels read from a
table, |n| <= 4.325, std 0.99999), the high 16 bits the holes: a pixel is missing with
probability round(p 2^16) / 2^16, within 2^-17 of p.
"""

from __future__ import annotations

import functools
import statistics
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxuav.fields import check, static
from jaxuav.sim import quadrotor as Q

SIGMA_AT_M = 5.0  # the range `depth_noise` is quoted at


@dataclass(frozen=True)
class SensorNoise:
    """The `env.sensors` config section. Static: a zero switches a model off, and the
    latencies size the delay lines."""

    depth_noise: float = static(0.0, "depth noise std at 5 m, m; grows as range^2 (stereo/ToF-like)")
    depth_quantum: float = static(0.0, "depth resolution: ranges rounded to multiples of it, m; 0: none")
    dropout: float = static(0.0, "probability that a pixel has no return (reads max_range)")
    edge_dropout: float = static(0.0, "probability that a pixel on a depth edge has no return")
    edge_jump: float = static(0.5, "range step to a 4-neighbour that makes a pixel an edge pixel, m")
    pos_noise: float = static(0.0, "state noise: std of the observed position, m per axis")
    vel_noise: float = static(0.0, "state noise: std of the observed velocity, m/s per axis")
    att_noise: float = static(0.0, "state noise: std of the observed attitude's error, rad per body axis")
    obs_latency: int = static(0, "decisions between an observation and the policy seeing it")
    action_latency: int = static(0, "decisions between an action and the PID flying it")

    def __post_init__(self):
        check(self)

    def problems(self) -> list[str]:
        out = []
        for name in ("depth_noise", "depth_quantum", "pos_noise", "vel_noise", "att_noise"):
            if not getattr(self, name) >= 0.0:
                out.append(f"{name} = {getattr(self, name)}: expected >= 0")
        for name in ("dropout", "edge_dropout"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                out.append(f"{name} = {getattr(self, name)}: expected a probability in [0, 1]")
        if not self.edge_jump > 0.0:
            out.append(f"edge_jump = {self.edge_jump}: expected > 0")
        for name in ("obs_latency", "action_latency"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                out.append(f"{name} = {v!r}: expected an integer >= 0 (decisions)")
        return out

    @property
    def depth_active(self) -> bool:
        return self.depth_noise > 0.0 or self.depth_quantum > 0.0 or self.dropout > 0.0 or self.edge_dropout > 0.0

    @property
    def state_active(self) -> bool:
        return self.pos_noise > 0.0 or self.vel_noise > 0.0 or self.att_noise > 0.0

    @property
    def random(self) -> bool:
        """Any model that draws random numbers."""
        return self.depth_active or self.state_active

    @property
    def active(self) -> bool:
        return self.random or self.obs_latency > 0 or self.action_latency > 0


def depth_std(depth, noise: SensorNoise):
    """sigma(d) = depth_noise (d / 5 m)^2, the range noise's std at range d."""
    return jnp.float32(noise.depth_noise / SIGMA_AT_M ** 2) * depth * depth


def edges(depth, jump: float):
    """bool [H, W]: pixels whose range differs from a 4-neighbour's by more than `jump` (> 0)."""
    d = jnp.asarray(depth, jnp.float32)

    def window(op, init, dims):  # over the pixel's row or column triple; the border pads with init
        return jax.lax.reduce_window(d, jnp.float32(init), op, dims, (1, 1), "SAME")

    # A 4-neighbour is more than `jump` farther iff the largest of the row and column triples
    # is (the pixel itself adds a step of 0 < jump), more than `jump` nearer iff the smallest
    # is: the step compared is the pixel's with that neighbour, and -inf / +inf padding makes
    # a neighbour outside the frame no edge. Windows, not shifted slices: on the CPU, where
    # XLA drops `optimization_barrier` before fusing, it fuses the ray cast into every slice
    # and casts each ray again per read, while a window reads the cast's stored result. On a
    # GPU the two lowerings measured the same within run-to-run noise (docs/results.md).
    hi = jnp.maximum(window(jax.lax.max, -np.inf, (1, 3)), window(jax.lax.max, -np.inf, (3, 1)))
    lo = jnp.minimum(window(jax.lax.min, np.inf, (1, 3)), window(jax.lax.min, np.inf, (3, 1)))
    return (hi - d > jump) | (d - lo > jump)


def _lowbias32(x):
    """C. Wellons' lowbias32 integer hash of uint32 x (two xorshift-multiply rounds)."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def pixel_bits(key, shape):
    """uint32 `shape` (at most 2^32 elements) of random bits, one word per element: the module
    docstring's keyed hash of the row-major index, its 64-bit seed drawn from `key` by threefry."""
    s = jax.random.bits(key, (2,), jnp.uint32)
    i = jnp.zeros(shape, jnp.uint32)
    for axis in range(len(shape)):
        i = i * jnp.uint32(shape[axis]) + jax.lax.broadcasted_iota(jnp.uint32, shape, axis)
    return _lowbias32(_lowbias32(i ^ s[0]) ^ s[1])


def normal16(bits):
    """N(0, 1) at the inverse CDF of the uniform (k + 1/2) / 2^16, k = the low 16 bits, read
    from a table of the 2^16 quantiles (256 KB): one load a pixel where erf_inv
    (`normal16_erf`) is a log and two polynomials: as the only depth model, 5% of the
    camera's rays/s against erf_inv's 15% (docs/results.md)."""
    return jnp.asarray(_normal16_levels())[bits & jnp.uint32(0xFFFF)]


@functools.cache
def _normal16_levels() -> np.ndarray:
    """float32 [2^16]: the N(0, 1) quantiles at (k + 1/2) / 2^16, computed in float64."""
    inv = statistics.NormalDist().inv_cdf
    return np.array([inv((k + 0.5) / 65536.0) for k in range(65536)], np.float32)


def normal16_erf(bits):
    """`normal16` computed by float32 erf_inv (within 2e-5 of the table's levels)."""
    k = (bits & jnp.uint32(0xFFFF)).astype(jnp.float32)
    # 2u - 1 = (2k + 1 - 2^16) / 2^16, exact in float32
    return jnp.float32(np.sqrt(2.0)) * jax.lax.erf_inv((2.0 * k - 65535.0) * jnp.float32(2.0 ** -16))


def _threshold16(p: float):
    """round(p 2^16): the high 16 bits of a pixel's word fall below it with that probability / 2^16."""
    return jnp.uint32(round(p * 65536))


def noisy_depth(key, depth, noise: SensorNoise, max_range: float):
    """One frame's depth [H, W] (m, clamped to max_range) as the sensor reports it (module
    docstring); the identity when `noise.depth_active` is False."""
    if not noise.depth_active:
        return depth
    depth = jnp.asarray(depth, jnp.float32)
    if noise.edge_dropout > 0.0:
        # The edge test reads each pixel's neighbours: the render materialised once, else XLA
        # would recompute the ray cast for every read. The other models read the pixel alone
        # and fuse into the render's own kernel.
        depth = jax.lax.optimization_barrier(depth)
    R = jnp.float32(max_range)
    bits = pixel_bits(key, depth.shape)  # one word a pixel: low half the noise, high half the holes
    out = depth
    if noise.depth_noise > 0.0:
        out = jnp.where(depth < R, depth + depth_std(depth, noise) * normal16(bits), R)
    if noise.depth_quantum > 0.0:
        q = jnp.float32(noise.depth_quantum)
        out = jnp.round(out / q) * q
    if noise.dropout > 0.0 or noise.edge_dropout > 0.0:
        t = _threshold16(noise.dropout)
        if noise.edge_dropout > 0.0:
            t = jnp.where(edges(depth, noise.edge_jump), _threshold16(max(noise.dropout, noise.edge_dropout)), t)
        out = jnp.where((bits >> 16) < t, R, out)
    return jnp.clip(out, 0.0, R)


def noisy_state(key, p, v, q, noise: SensorNoise):
    """(p, v, q) as the state estimate reports them (module docstring); unchanged when
    `noise.state_active` is False."""
    if not noise.state_active:
        return p, v, q
    kp, kv, kq = jax.random.split(key, 3)
    if noise.pos_noise > 0.0:
        p = p + noise.pos_noise * jax.random.normal(kp, (3,), jnp.float32)
    if noise.vel_noise > 0.0:
        v = v + noise.vel_noise * jax.random.normal(kv, (3,), jnp.float32)
    if noise.att_noise > 0.0:
        # q exp(dtheta / 2): a rotation by the body-frame angle vector dtheta, still unit.
        q = Q.quat_integrate(q, noise.att_noise * jax.random.normal(kq, (3,), jnp.float32), 1.0)
    return p, v, q


def delay_line(x, k: int):
    """A delay line of k decisions full of `x` (a pytree): each leaf stacked k times."""
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (k,) + jnp.shape(a)), x)


def delay(line, x):
    """(what entered `line` len(line) decisions ago, the line with `x` in): x itself
    comes out len(line) calls later."""
    out = jax.tree.map(lambda b: b[0], line)
    line = jax.tree.map(lambda b, a: jnp.concatenate([b[1:], a[None].astype(b.dtype)], 0), line, x)
    return out, line
