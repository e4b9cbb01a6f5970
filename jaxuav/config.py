"""Training configuration: frozen dataclasses, named presets, overrides, JSON round trip.

Sizes (drone count, window, batch, image size) are static: they shape arrays and jitted
programs. Rates and coefficients are plain numbers that the update reads as constants; a
config is never mutated, `override` returns a new one.

Presets:
    cpu     the default of `python train.py`: sensor-only GTrXL-SAC on env1, sized to finish
            in minutes on a 2-core CPU
    gpu     the recipe that reached 90% eval success on env1 within 5 minutes on one GPU in
            three seeds of three (GTrXL-SAC): 1,024 drones, batch 512 x 4 updates a step, the
            paper's window, n-step targets of 10, reward scale 10, spread starts 0.5
    gpu_mlp the gpu recipe for MLP-SAC (which `--agent mlp` takes on a GPU): 16 updates a
            step, not 4; three seeds of three reached 90% within 5 minutes
    gpu_images  the gpu recipe, multimodal 144 x 256: 256 drones, batch 32, replay 300,000,
            one-step targets, one CNN for both twin critics
    paper   Table 4 as written (lr 6e-4, replay 100,000, batch 256, 1,000 random steps)
    paper_images  multimodal 144 x 256; lr 1e-4 with exponential decay (paper 5.2)
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field, fields
from typing import Any

from jaxuav.networks import CNN_CONVS, CNN_MIN_SIDE, NetworkConfig
from jaxuav.rewards import RewardParams


@dataclass(frozen=True)
class SACConfig:
    """SAC (paper 3.3, eqs. 12-16; Table 4)."""

    gamma: float = 0.99
    tau: float = 0.005  # soft target update every gradient step (Table 4: frequency 1)
    init_alpha: float = 0.2
    # r in the critic target is multiplied by this (Haarnoja et al. 2018's reward scale; the
    # paper: 1). It sets the task reward against the entropy bonus alpha H (sac.py); Q and
    # its metrics are in scaled units, episode returns are not.
    reward_scale: float = 1.0
    target_entropy: float | None = None  # H_0 for actions scaled to [-1, 1]; None: -|A| (sac.py)
    learning_rate: float = 6e-4
    lr_schedule: str = "constant"  # or "exponential"
    lr_decay_rate: float = 0.5  # per lr_decay_steps updates, for "exponential"
    lr_decay_steps: int = 100_000
    batch_size: int = 256
    window: int = 16  # eta: steps of history recomputed per sampled window
    # Replayed steps before each learning window that only give it context (R2D2's burn-in):
    # no loss is taken at them, so a fitted position's attention (eta back per layer) reaches
    # before the window as acting's memory does (GTrXL only; sac.py, DESIGN "Windows and burn-in").
    burn_in: int = 0
    # Steps the critic's target looks ahead (n-step return, sac.py); 1 is the paper's eq. 13.
    n_step: int = 1
    grad_updates_per_step: int = 1  # per vectorised env step (all drones)
    max_grad_norm: float = 10.0  # global-norm gradient clipping; 0 turns it off


@dataclass(frozen=True)
class TrainConfig:
    scene: str = "scenes/env1.toml"
    agent: str = "gtrxl"  # or "mlp"
    obs: str = "sensor"  # or "multimodal"
    image_hw: tuple = (144, 256)
    num_drones: int = 16
    total_steps: int = 32_000  # environment steps, all drones together
    random_steps: int = 1_000  # random actions, and replay fill before learning (Table 4's training start)
    replay_size: int = 100_000  # transitions, all drones together (Table 4)
    max_episode_steps: int = 200  # Table 3
    spread_starts: float = 0.0  # training episodes started along the corridor (EnvConfig); eval never
    iters_per_chunk: int = 50  # vectorised steps per jitted call (logging granularity)
    eval_every: int = 5  # chunks
    eval_episodes: int = 16
    keep_checkpoints: int = 3
    checkpoint_replay: bool | None = None  # None: when the replay is small (checkpoint.includes_replay)
    seed: int = 0
    d_model: int = NetworkConfig.d_model  # network sizes: defaults from networks.py / gtrxl.py
    num_layers: int = NetworkConfig.num_layers
    num_heads: int = NetworkConfig.num_heads
    mlp_hidden: int = NetworkConfig.mlp_hidden
    dtype: str = NetworkConfig.dtype
    scan_layers: bool = NetworkConfig.scan_layers  # GTrXL layers as one lax.scan (default: unrolled)
    cnn_chunk: int = NetworkConfig.cnn_chunk  # images per rematerialised CNN step; 0: all at once
    cnn_conv: str = NetworkConfig.cnn_conv  # the CNN's convolutions: 'xla' or 'patches' (networks.py)
    share_critic_cnn: bool = NetworkConfig.share_critic_cnn  # multimodal: one CNN for both twin critics
    actor_reads_critic_cnn: bool = NetworkConfig.actor_reads_critic_cnn  # and the actor reads it (DrQ)
    sac: SACConfig = field(default_factory=SACConfig)
    rewards: RewardParams = field(default_factory=RewardParams)  # eqs. 25-30; defaults are the paper's

    def __post_init__(self):
        problems = []
        if self.agent not in ("gtrxl", "mlp"):
            problems.append(f"agent = {self.agent!r}: expected 'gtrxl' or 'mlp'")
        if self.obs not in ("sensor", "multimodal"):
            problems.append(f"obs = {self.obs!r}: expected 'sensor' or 'multimodal'")
        for name in ("num_drones", "total_steps", "iters_per_chunk", "eval_every", "eval_episodes",
                     "max_episode_steps", "keep_checkpoints", "d_model", "num_layers", "num_heads", "mlp_hidden"):
            if getattr(self, name) < 1:
                problems.append(f"{name} = {getattr(self, name)}: expected >= 1")
        for name in ("random_steps", "replay_size", "cnn_chunk"):
            if getattr(self, name) < 0:
                problems.append(f"{name} = {getattr(self, name)}: expected >= 0")
        if self.agent == "gtrxl" and self.d_model % max(self.num_heads, 1):
            problems.append(f"d_model = {self.d_model}, num_heads = {self.num_heads}: d_model must be a "
                            f"multiple of num_heads")
        if self.cnn_conv not in CNN_CONVS:
            problems.append(f"cnn_conv = {self.cnn_conv!r}: expected {' or '.join(map(repr, CNN_CONVS))}")
        if self.dtype not in ("float32", "bfloat16"):
            problems.append(f"dtype = {self.dtype!r}: expected 'float32' or 'bfloat16'")
        if self.share_critic_cnn and self.obs != "multimodal":
            problems.append(f"share_critic_cnn = true with obs = {self.obs!r}: only the multimodal critics "
                            f"have a CNN to share (set share_critic_cnn = false)")
        if self.actor_reads_critic_cnn and not self.share_critic_cnn:
            problems.append("actor_reads_critic_cnn = true with share_critic_cnn = false: the actor reads the "
                            "one CNN the twin critics share (set share_critic_cnn = true, or "
                            "actor_reads_critic_cnn = false)")
        if min(self.image_hw) < 1:
            problems.append(f"image_hw = {list(self.image_hw)}: expected a positive height and width")
        elif self.obs == "multimodal" and min(self.image_hw) < CNN_MIN_SIDE:
            problems.append(f"image_hw = {list(self.image_hw)}: too small for the paper's CNN (Table 1), which "
                            f"needs a height and width of at least {CNN_MIN_SIDE}")
        if self.sac.burn_in > 0 and self.agent != "gtrxl":
            problems.append(f"sac.burn_in = {self.sac.burn_in}: only the GTrXL agent has a history to burn in "
                            f"(agent = {self.agent!r}); use 0")
        if self.replay_size // max(self.num_drones, 1) < self.sequence_length + 1:
            problems.append(
                f"replay_size = {self.replay_size}: holds {self.replay_size // max(self.num_drones, 1)} steps per "
                f"drone, fewer than a sampled sequence of {self.sequence_length} plus one"
            )
        if self.window > self.max_episode_steps:
            problems.append(f"sac.window = {self.window}: longer than an episode (max_episode_steps = "
                            f"{self.max_episode_steps}), so every window would span episodes it cannot attend across")
        if self.sac.batch_size > self.replay_size:
            problems.append(f"sac.batch_size = {self.sac.batch_size}: more windows than the replay holds "
                            f"transitions (replay_size = {self.replay_size})")
        if not 0.0 <= self.spread_starts <= 1.0:
            problems.append(f"spread_starts = {self.spread_starts}: expected a fraction in [0, 1]")
        if self.sac.lr_schedule not in ("constant", "exponential"):
            problems.append(f"sac.lr_schedule = {self.sac.lr_schedule!r}: expected 'constant' or 'exponential'")
        problems += _sac_problems(self.sac)
        if not 0.0 <= self.rewards.r2_progress <= 1.0:
            problems.append(f"rewards.r2_progress = {self.rewards.r2_progress}: expected a fraction in [0, 1]")
        if self.rewards.v_min < 0.0 or self.rewards.d_safe < 0.0:
            problems.append(f"rewards.v_min = {self.rewards.v_min}, rewards.d_safe = {self.rewards.d_safe}: "
                            "expected >= 0")
        if problems:
            raise ValueError("bad training config: " + "; ".join(problems))

    @property
    def window(self) -> int:
        """Steps per learning window: eta for GTrXL, 1 for the memoryless MLP baseline."""
        return self.sac.window if self.agent == "gtrxl" else 1

    @property
    def sequence_length(self) -> int:
        """Consecutive records per replayed sample: the burn-in, the window's eta, and the
        n_step records its last fitted position looks ahead to (eta + 1 at n_step 1)."""
        return self.sac.burn_in + self.window + self.sac.n_step

    @property
    def replay_capacity(self) -> int:
        """Rows per drone of the time-major replay."""
        return max(self.replay_size // self.num_drones, self.sequence_length + 1)

    @property
    def env_steps_per_chunk(self) -> int:
        """Env steps (all drones) of one jitted chunk: the logging and checkpointing granularity."""
        return self.iters_per_chunk * self.num_drones

    @property
    def iterations(self) -> int:
        """Vectorised env steps, rounded up to whole chunks."""
        return -(-self.total_steps // self.env_steps_per_chunk) * self.iters_per_chunk


def _sac_problems(sac: SACConfig) -> list[str]:
    """Values outside the range where eqs. 12-16 mean anything (a negative alpha or rate, a
    discount past 1), named, before anything compiles."""
    checks = (
        ("batch_size", sac.batch_size >= 1, ">= 1"),
        ("window", sac.window >= 1, ">= 1"),
        ("burn_in", sac.burn_in >= 0, ">= 0"),
        ("n_step", sac.n_step >= 1, ">= 1"),
        ("grad_updates_per_step", sac.grad_updates_per_step >= 0, ">= 0"),
        ("gamma", 0.0 <= sac.gamma < 1.0, "in [0, 1)"),
        ("tau", 0.0 < sac.tau <= 1.0, "in (0, 1]"),
        ("init_alpha", sac.init_alpha > 0.0, "> 0 (log alpha is learned)"),
        ("reward_scale", sac.reward_scale > 0.0, "> 0"),
        ("learning_rate", sac.learning_rate > 0.0, "> 0"),
        ("lr_decay_rate", 0.0 < sac.lr_decay_rate <= 1.0, "in (0, 1]"),
        ("lr_decay_steps", sac.lr_decay_steps >= 1, ">= 1"),
        ("max_grad_norm", sac.max_grad_norm >= 0.0, ">= 0 (0: no clipping)"),
        ("target_entropy", sac.target_entropy is None or math.isfinite(sac.target_entropy), "finite or null"),
    )
    return [f"sac.{name} = {getattr(sac, name)}: expected {want}" for name, ok, want in checks if not ok]


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


# The sizes and aids that reached 90% eval success on env1 on one GPU (bench/BENCHMARKS.md;
# docs/DESIGN.md "The gpu preset is the measured recipe"). n_step 10, not eq. 13's one step:
# GTrXL-SAC reached 90% within 5 minutes in seeds 0-2 at 10 (H100, 2026-12-21 twentieth
# session: 175, 100 and 100 s), in 2 of 3 at 1; MLP-SAC in 2 of 3 at 10, none at 1.
_GPU = dict(
    num_drones=1024, total_steps=4_000_000, random_steps=20_480, replay_size=2_000_000,
    iters_per_chunk=50, eval_every=2, eval_episodes=64, spread_starts=0.5,
    sac=dict(batch_size=512, window=16, grad_updates_per_step=4, reward_scale=10.0, n_step=10),
)

PRESETS: dict[str, dict[str, Any]] = {
    # reward_scale 10 as in the gpu recipe: at 1, `python train.py` ended passing env1's first
    # obstacle in 0 of 16 eval episodes (hovering to the time limit); at 10, in 16 of 16 in
    # two seeds of two (bench/BENCHMARKS.md, 2026-12-16).
    # 32,000 steps, not 40,000: the 2-core CPU took 9 min 50-54 s for 40,000 on its slower
    # days (the 10-minute budget of the README's main job); the policy passes the first
    # obstacle in 16 of 16 evaluation episodes at 32,000 as at 40,000. The replay holds every step.
    # n_step 10, not the paper's one-step target (eq. 13): over seeds 0-2 the final policy passed
    # the first obstacle in 16 of 16 episodes and two obstacles in each seed; at n_step 1, seed 1
    # ended passing it in 1 of 16, seed 2 passed one obstacle (bench/BENCHMARKS.md, 2026-12-18).
    "cpu": dict(
        num_drones=16, total_steps=32_000, random_steps=1_000, replay_size=40_000,
        iters_per_chunk=50, eval_every=5, eval_episodes=16,
        sac=dict(batch_size=64, window=8, grad_updates_per_step=1, learning_rate=6e-4, reward_scale=10.0,
                 n_step=10),
    ),
    "gpu": _GPU,
    # MLP-SAC at the gpu recipe with 16 updates a step: 90% within 5 minutes in seeds 0-2 (H100,
    # 2026-12-22 twenty-third session: 83.9, 37.1 and 57.5 s, 1.0-1.6M env steps), where at 4
    # seeds 0 and 1 did and seed 2 stalled before the S-curve for 7.5M env steps. Its update is
    # cheap beside the env step (about 0.45 ms against 9 ms on an H200), so replaying each
    # transition four times as often cost the 5-minute runs little: 3.3-3.6e4 env steps/s,
    # evaluations included. GTrXL-SAC keeps the gpu preset's 4, the setting measured for it.
    "gpu_mlp": _merge(_GPU, dict(agent="mlp", sac=dict(grad_updates_per_step=16))),
    # The gpu recipe with the camera, cut to fit one card: 300,000 uint8 frames of 144 x 256 are
    # 10.3 GiB of replay. One CNN for both twin critics (DrQ's, not Table 2's one each): 1.52x the
    # env steps a second (657 against 432 on an H100), and its 10-minute run reached 100% eval
    # success at 470 s, where the twins' own CNNs passed at most 3 obstacles in their runs.
    # n_step stays 1: at 10 the camera agent passed at most 0.27 obstacles in 10 minutes
    # (bench/BENCHMARKS.md, 2026-12-21, nineteenth and twentieth sessions). cnn_chunk stays 1:
    # all at once the chunk ran 1.57x faster on an H100, but with 13.9 GiB of temporaries where
    # 1 needs 1.1 (XLA's plan, beside 10.3 GiB of replay and state; 2026-12-22).
    "gpu_images": dict(
        obs="multimodal", num_drones=256, total_steps=4_000_000, random_steps=20_480, replay_size=300_000,
        iters_per_chunk=50, eval_every=2, eval_episodes=64, spread_starts=0.5, share_critic_cnn=True,
        sac=dict(batch_size=32, window=16, grad_updates_per_step=4, reward_scale=10.0, n_step=1),
    ),
    "paper": dict(
        num_drones=1, total_steps=200_000, random_steps=1_000, replay_size=100_000,
        iters_per_chunk=200, eval_every=10, eval_episodes=8,
        sac=dict(batch_size=256, window=16, grad_updates_per_step=1, learning_rate=6e-4),
    ),
    "paper_images": dict(
        obs="multimodal", num_drones=1, total_steps=200_000, random_steps=1_000, replay_size=100_000,
        iters_per_chunk=200, eval_every=10, eval_episodes=8,
        sac=dict(batch_size=256, window=16, learning_rate=1e-4, lr_schedule="exponential"),
    ),
}


SECTIONS = {"sac": SACConfig, "rewards": RewardParams}  # nested sections of TrainConfig


def _build(cls, values: dict, where: str = ""):
    known = {f.name: f for f in fields(cls)}
    kw = {}
    for k, v in values.items():
        if k not in known:
            raise ValueError(f"unknown config field {where}{k!r} (known: {', '.join(known)})")
        if k in SECTIONS and cls is TrainConfig:
            if not isinstance(v, dict):
                raise ValueError(f"config section {k!r} = {v!r}: expected a table of fields")
            v = _build(SECTIONS[k], v, f"{k}.")
        elif k == "image_hw":
            if not (isinstance(v, (list, tuple)) and len(v) == 2 and all(_is_int(x) for x in v)):
                raise ValueError(f"config field 'image_hw' = {v!r}: expected [height, width], two integers")
            v = tuple(int(x) for x in v)
        else:
            v = _checked(f"{where}{k}", str(known[k].type), v)
        kw[k] = v
    return cls(**kw)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


_KINDS = {  # annotation -> (accepts, what the error says it expected)
    "int": (_is_int, "an integer"),
    "float": (lambda x: isinstance(x, float) and math.isfinite(x), "a finite number"),
    "bool": (lambda x: isinstance(x, bool), "true or false"),
    "str": (lambda x: isinstance(x, str), "a string"),
}


def _checked(name: str, type_: str, v):
    """A field's value against its annotation ('int', 'float', 'bool', 'str', 'T | None'), so
    that `--set sac.batch_size=abc` or a hand-edited config.json is refused by name, not by a
    comparison deep in validation."""
    if type_.endswith(" | None"):
        if v is None:
            return v
        type_ = type_[: -len(" | None")]
    if type_ == "float" and _is_int(v):
        return float(v)  # `--set rewards.r2_progress=1` parses as an int
    accepts, expected = _KINDS.get(type_, (lambda x: True, ""))
    if not accepts(v):
        raise ValueError(f"config field {name!r} = {v!r}: expected {expected}")
    return v


def preset(name: str = "cpu", **overrides) -> TrainConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r} (known: {', '.join(PRESETS)})")
    base = to_dict(TrainConfig())
    merged = _merge(base, PRESETS[name])
    return _build(TrainConfig, _merge(merged, overrides))


def default_preset(backend: str, obs: str | None = None, agent: str | None = None) -> str:
    """The preset a run takes when none is named: cpu, or on a GPU backend gpu_images
    (multimodal), gpu_mlp (sensor, MLP-SAC) or gpu (sensor, GTrXL-SAC)."""
    if backend != "gpu":
        return "cpu"
    if obs == "multimodal":
        return "gpu_images"
    return "gpu_mlp" if agent == "mlp" else "gpu"


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(d: dict) -> TrainConfig:
    return _build(TrainConfig, d)


def to_json(cfg) -> str:
    return json.dumps(to_dict(cfg), indent=1, sort_keys=True)


def override(cfg: TrainConfig, assignments: list[str]) -> TrainConfig:
    """Apply `field=value` / `sac.field=value` strings (values parsed as JSON when they can be)."""
    d = to_dict(cfg)
    for a in assignments:
        if "=" not in a:
            raise ValueError(f"override {a!r}: expected FIELD=VALUE")
        key, raw = a.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = d
        parts = key.split(".")
        for p in parts[:-1]:
            if p not in node or not isinstance(node[p], dict):
                raise ValueError(f"override {a!r}: {p!r} is not a config section")
            node = node[p]
        if parts[-1] not in node:
            raise ValueError(f"override {a!r}: unknown field {key!r}")
        if isinstance(node[parts[-1]], dict) and isinstance(value, dict):
            # A whole section (`sac={"gamma": 0.9}`) sets the fields it names; the others keep
            # the preset's values instead of falling back to the dataclass defaults.
            value = {**node[parts[-1]], **value}
        node[parts[-1]] = value
    return from_dict(d)
