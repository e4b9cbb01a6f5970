"""A convolutional depth autoencoder: the encoder's config section and its pure functions.

    config = EncoderConfig(latent=64)
    ae = make_autoencoder(config)
    params = ae.init(key)                    # {'encoder': ..., 'decoder': ...}
    z = ae.encode(params, image_u8)          # uint8 [..., H, W] (the camera's frame) -> f32 [..., latent]
    y = ae.decode(params, z)                 # f32 [..., latent] -> f32 [..., h, w] in [0, 1]
    x = ae.preprocess(image_u8)              # the frame as the encoder reads it, f32 [..., h, w]

The idea is the "deep collision encoder" of Kulkarni & Alexis 2024 (Aerial Gym): compress
depth frames into a small latent offline, so that a policy can learn on the latent instead of
raw images. Their encoder is a beta-VAE; this one is a deterministic autoencoder (the latent
is a point, not a distribution's mean), which is all a policy reading it needs.

Images. The encoder takes the environment's observation image as it is, grayscale uint8
[H, W] = `EnvConfig.camera.shape` (near bright, `camera.to_grayscale`), with any leading
axes. `preprocess` scales it to [0, 1] and reduces it by `downsample` per side with a max
over each block: in grayscale a max is the nearest depth in the block, so a thin or distant
obstacle that an average would fade stays at full strength, and the input errs towards the
near side. The decoder's output and the training targets are in the same units at the same
resolution (h, w) = (H, W) / downsample: 1 - depth / max_range.

Architecture. Encoder: per entry of `channels`, a 3 x 3 convolution of stride 2 (SAME
padding, so a side of n becomes ceil(n / 2)) and ELU, then a dense layer to `latent`.
Decoder: a dense layer to the last feature map, then per stage, in reverse, a nearest
neighbour upsampling by 2 cropped to that stage's input size and a 3 x 3 convolution with
ELU; a last 3 x 3 convolution to one channel and a sigmoid. Upsampling then convolving
avoids the checkerboard of strided transposed convolutions (Odena et al. 2016, "Deconvolution
and checkerboard artifacts"). Any image side works (SAME padding never vanishes a map).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxuav.fields import check, dynamic, section, static
from jaxuav.sim.camera import Camera

TARGETS = ("depth", "collision")


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """An encoder's training run: the camera it reads, its sizes, its target and optimiser.

    The camera section must be the environment's (`env.camera`) for the encoder to read the
    environment's frames; a checkpoint keeps it (`train.load`).
    """

    camera: Camera = section(Camera, "the depth camera whose frames the encoder reads (the env's `env.camera`)")
    downsample: int = static(2, "the encoder reads the frame reduced by this factor per side (max of gray over each block)")
    latent: int = static(64, "latent size (Kulkarni & Alexis 2024: 64)")
    channels: tuple[int, ...] = static((16, 32, 64, 64), "output channels of the encoder's stride-2 3x3 convolutions, "
                                                         "in order (the decoder mirrors them)")
    target: str = static("collision", "'depth' (reconstruct the input) or 'collision' (the depth of obstacles "
                                      "inflated by the drone's radius, Kulkarni & Alexis 2024)")
    drone_radius: float = static(0.25, "the drone sphere's radius in metres (the collision target's inflation, "
                                       "the poses' clearance, and the radius the scene is checked for)")
    max_tilt_deg: float = static(35.0, "frames' tilt (roll and pitch together) drawn uniform up to this, degrees "
                                       "(the PID's tilt limit)")
    max_yaw_deg: float = static(15.0, "frames' yaw drawn uniform in +- this, degrees (the PID holds the nose on +y)")
    learning_rate: float = dynamic(1e-3, "Adam learning rate")
    batch_size: int = static(64, "frames a step, each from its own layout and pose, rendered on the device")
    steps: int = static(4000, "Adam steps")
    chunk_steps: int = static(500, "steps per jitted lax.scan between progress lines")
    eval_frames: int = static(512, "held-out frames (from layouts of keys never used in training) for the errors")
    seed: int = static(0, "seed of the initial parameters, the training frames and the held-out frames")

    def __post_init__(self):
        check(self)
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))

    def problems(self) -> list[str]:
        out = []
        for name in ("downsample", "latent", "batch_size", "steps", "chunk_steps", "eval_frames"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                out.append(f"{name} = {v!r}: expected an integer >= 1")
        chans = tuple(self.channels)
        if not chans or any(isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in chans):
            out.append(f"channels = {list(chans)!r}: expected one or more integers >= 1")
        if self.target not in TARGETS:
            out.append(f"target = {self.target!r}: expected 'depth' or 'collision'")
        if not (isinstance(self.drone_radius, (int, float)) and 0.0 < self.drone_radius < math.inf):
            out.append(f"drone_radius = {self.drone_radius!r}: expected a positive number of metres")
        if not 0.0 <= self.max_tilt_deg < 90.0:
            out.append(f"max_tilt_deg = {self.max_tilt_deg!r}: expected a value in [0, 90)")
        if not 0.0 <= self.max_yaw_deg <= 180.0:
            out.append(f"max_yaw_deg = {self.max_yaw_deg!r}: expected a value in [0, 180]")
        if not (isinstance(self.learning_rate, (int, float)) and 0.0 < self.learning_rate < math.inf):
            out.append(f"learning_rate = {self.learning_rate!r}: expected a positive number")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**32:
            out.append(f"seed = {self.seed!r}: expected an integer in [0, 2^32)")
        d = self.downsample
        if isinstance(d, int) and d >= 1:
            for name in ("height", "width"):
                n = getattr(self.camera, name)
                if n % d:
                    out.append(f"downsample = {d}: expected a divisor of camera.{name} = {n}")
        return out

    @property
    def input_hw(self) -> tuple[int, int]:
        """(h, w) the encoder reads and the decoder writes: the camera's size / downsample."""
        return self.camera.height // self.downsample, self.camera.width // self.downsample


def stage_shapes(config: EncoderConfig) -> list[tuple[int, int]]:
    """(h, w) of the input and of every convolution's output: ceil-halving per stage."""
    h, w = config.input_hw
    out = [(h, w)]
    for _ in config.channels:
        h, w = -(-h // 2), -(-w // 2)
        out.append((h, w))
    return out


class Encoder(nn.Module):
    """[N, h, w] in [0, 1] -> [N, latent] (module docstring: Architecture)."""

    config: EncoderConfig

    @nn.compact
    def __call__(self, x):
        x = (x - 0.5)[..., None]
        for c in self.config.channels:
            x = nn.elu(nn.Conv(c, (3, 3), strides=2, padding="SAME")(x))
        return nn.Dense(self.config.latent)(x.reshape(x.shape[0], -1))


class Decoder(nn.Module):
    """[N, latent] -> [N, h, w] in [0, 1] (module docstring: Architecture)."""

    config: EncoderConfig

    @nn.compact
    def __call__(self, z):
        cfg = self.config
        shapes = stage_shapes(cfg)
        h, w = shapes[-1]
        x = nn.elu(nn.Dense(h * w * cfg.channels[-1])(z)).reshape(z.shape[0], h, w, cfg.channels[-1])
        outs = list(cfg.channels[:-1])[::-1] + [cfg.channels[0]]
        for (h, w), c in zip(shapes[-2::-1], outs):
            x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)[:, :h, :w]
            x = nn.elu(nn.Conv(c, (3, 3), padding="SAME")(x))
        return nn.sigmoid(nn.Conv(1, (3, 3), padding="SAME")(x))[..., 0]


def reduce_frame(x, factor: int):
    """Max over factor x factor blocks of [..., H, W] (H, W multiples of factor)."""
    if factor == 1:
        return x
    H, W = x.shape[-2:]
    x = x.reshape(x.shape[:-2] + (H // factor, factor, W // factor, factor))
    return jnp.max(x, axis=(-3, -1))


@dataclasses.dataclass(frozen=True)
class AutoEncoder:
    """The encoder's pure functions (`make_autoencoder`); jit them at the top, vmap freely.

    init(key) -> params {'encoder', 'decoder'}
    preprocess(image_u8 [..., H, W]) -> f32 [..., h, w] in [0, 1]
    encode(params, image_u8 [..., H, W]) -> f32 [..., latent]    (reads params['encoder'] only)
    decode(params, latent [..., latent]) -> f32 [..., h, w] in [0, 1]
    reconstruct(params, image_u8) -> decode(params, encode(params, image_u8))
    """

    config: EncoderConfig
    init: Callable
    preprocess: Callable
    encode: Callable
    decode: Callable
    reconstruct: Callable


def make_autoencoder(config: EncoderConfig) -> AutoEncoder:
    """The pure functions of an autoencoder with `config`'s sizes (see `AutoEncoder`)."""
    enc, dec = Encoder(config), Decoder(config)
    H, W = config.camera.shape
    h, w = config.input_hw

    def preprocess(image):
        if image.shape[-2:] != (H, W):
            raise ValueError(f"encoder: image is {image.shape[-2]} x {image.shape[-1]}, but the encoder reads the "
                             f"camera's {H} x {W} frames")
        return reduce_frame(jnp.asarray(image).astype(jnp.float32) / 255.0, config.downsample)

    def _flat(fn, x, tail: int):
        lead = x.shape[: x.ndim - tail]
        y = fn(x.reshape((-1,) + x.shape[x.ndim - tail:]))
        return y.reshape(lead + y.shape[1:])

    def encode(params, image):
        return _flat(lambda x: enc.apply({"params": params["encoder"]}, x), preprocess(image), 2)

    def decode(params, z):
        z = jnp.asarray(z, jnp.float32)
        if z.shape[-1] != config.latent:
            raise ValueError(f"decoder: latent has {z.shape[-1]} values, expected {config.latent}")
        return _flat(lambda x: dec.apply({"params": params["decoder"]}, x), z, 1)

    def flax_init(key):
        k_enc, k_dec = jax.random.split(key)
        return {"encoder": enc.init(k_enc, jnp.zeros((1, h, w), jnp.float32))["params"],
                "decoder": dec.init(k_dec, jnp.zeros((1, config.latent), jnp.float32))["params"]}

    def init(key):
        # LeCun normal kernels (variance 1 / fan-in; flax's default truncates the normal) and
        # zero biases, drawn in one call: flax's own init compiles a generator per kernel and
        # runs the forward pass, 8 s of XLA compilation on a 2-core CPU for a few thousand
        # numbers.
        shapes = jax.eval_shape(flax_init, key)
        flat, tree = jax.tree_util.tree_flatten_with_path(shapes)
        sizes = [math.prod(x.shape) for _, x in flat]
        noise = jax.random.normal(key, (sum(sizes),), jnp.float32)
        leaves, offset = [], 0
        for (path, x), n in zip(flat, sizes):
            if jax.tree_util.keystr(path).endswith("['kernel']"):
                fan_in = math.prod(x.shape[:-1])
                leaves.append(noise[offset:offset + n].reshape(x.shape) / math.sqrt(fan_in))
            else:
                leaves.append(jnp.zeros(x.shape, x.dtype))
            offset += n
        return jax.tree_util.tree_unflatten(tree, leaves)

    def reconstruct(params, image):
        return decode(params, encode(params, image))

    return AutoEncoder(config, init, preprocess, encode, decode, reconstruct)


@dataclasses.dataclass(frozen=True, eq=False)
class FrozenEncoder:
    """A trained encoder with its parameters fixed, as `envs.CorridorEnv(encoder=...)` reads it:
    `encode(image_u8 [H, W]) -> f32 [latent]`. The parameters are constants of every program
    that calls it and the output is gradient-stopped, so no loss trains them. `source` says
    where they came from (a checkpoint's path), for the run's first lines."""

    config: EncoderConfig
    params: dict
    source: str = ""

    def __post_init__(self):
        # Built once: `encode` runs in every trace of the env's step.
        object.__setattr__(self, "_ae", make_autoencoder(self.config))

    @property
    def latent(self) -> int:
        return self.config.latent

    @property
    def camera(self) -> Camera:
        return self.config.camera

    def encode(self, image):
        return jax.lax.stop_gradient(self._ae.encode(self.params, image))
