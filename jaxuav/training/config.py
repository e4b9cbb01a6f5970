"""The training run's config tree, its presets, derived sizes, overrides and JSON round trip.

    TrainConfig                    the run: scene, seed, drones, steps, replay, chunks, evaluation
      env:  EnvConfig              envs/corridor.py: observation, episode rules
        camera:  Camera            sim/camera.py: the depth camera
        rewards: RewardParams      envs/rewards.py: eqs. 25-30
      net:  NetworkConfig          agents/networks.py: which agent, how its CNN runs
        gtrxl: GTrXLConfig         agents/gtrxl.py: the GTrXL's sizes
      sac:  SACConfig              agents/sac.py: eqs. 12-16, Table 4
      ppo:  PPOConfig              agents/ppo.py: Table 3 (algo = 'ppo')
      dagger: DaggerConfig         training/dagger.py: the expert labels the states flown (DAgger)
      curriculum: CurriculumConfig training/curriculum.py: a pool family's obstacle count rising with success

Each section is a frozen dataclass declared beside the code that reads it; every field is
marked static (it shapes the jitted program) or dynamic (a number the program reads;
`jaxuav.fields`). What follows from several sections (the GTrXL's memory length, the
network's image size, the replay's capacity, the chunk counts) is computed in one pure
function, `derive`. A config is never mutated: `override` returns a new one.

Presets:
    cpu     the default of `python train.py`: sensor-only MLP-SAC on env1 with expert
            demonstrations, sized to reach the goal within 10 minutes on a 2-core CPU
    cpu_gtrxl  sensor-only GTrXL-SAC on env1 in minutes on a 2-core CPU (no demonstrations;
            `--agent gtrxl` and `--obs multimodal` take it on the CPU)
    gpu     the recipe that reached 90% eval success on env1 within 5 minutes on one GPU in
            three seeds of three (GTrXL-SAC, on an H100; two of three within 1.23M env steps
            in a job that shared an H200): 1,024 drones, batch 512 x 4 updates a step, the
            paper's window, n-step targets of 10, reward scale 10, spread starts 0.5; with
            `demos=64` and `net.critic_layer_norm=true` three of three within 0.41M
    gpu_mlp the gpu recipe for MLP-SAC (which `--agent mlp` takes on a GPU): 16 updates a
            step, not 4; three seeds of three reached 90% within 5 minutes
    gpu_encoder  the camera agent on a pretrained depth encoder's latent (`--obs multimodal`
            on a GPU): the gpu recipe with demonstrations, layer-normalised critics, the
            disturbance observer and `encoder = "auto"`; 90% at 0.41M env steps and 100% at
            the end (one seed, on an H200)
    gpu_images  the gpu recipe with the paper's end-to-end CNN, multimodal 144 x 256: 256
            drones, batch 32, replay 300,000, one-step targets, one CNN for both twin critics
            (`--obs multimodal --set encoder=end_to_end` on a GPU)
    cpu_ppo MLP-PPO (`--set algo=ppo` on the CPU; `--agent gtrxl` for GTrXL-PPO), Table 3's
            coefficients, 64 drones
    gpu_ppo PPO at the gpu preset's drone count (`--set algo=ppo` on a GPU backend)
    paper   Table 4 as written (lr 6e-4, replay 100,000, batch 256, 1,000 random steps)
    paper_images  multimodal 144 x 256; lr 1e-4 with exponential decay (paper 5.2)

config.json carries `"schema": SCHEMA`. A config written before the tree (flat fields such as
`agent`, `image_hw`, `max_episode_steps`) is migrated field by field on load (`migrate`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

from jaxuav import fields as F
from jaxuav.agents.networks import CNN_MIN_SIDE, NetworkConfig, NetworkSpec
from jaxuav.agents.ppo import PPOConfig
from jaxuav.agents.sac import SACConfig
from jaxuav.envs.corridor import EnvConfig
from jaxuav.fields import ConfigError, section, static
from jaxuav.training.curriculum import CurriculumConfig
from jaxuav.training.dagger import DaggerConfig

SCHEMA = 2
ALGOS = ("sac", "ppo")
GEMMS = ("triton", "cublas")
END_TO_END = "end_to_end"  # `encoder`: the paper's CNN on the images, no pretrained encoder


@dataclass(frozen=True)
class TrainConfig:
    """A training run (paper Algorithm 1, Table 4): the run's own fields and its sections."""

    # With net.arch the paper's four agents: SAC, GTrXL-SAC, PPO and GTrXL-PPO.
    algo: str = static("sac", "'sac' (paper 3.3, Table 4) or 'ppo' (the paper's on-policy baseline, Table 3)")
    scene: str = static("scenes/env1.toml", "scene TOML file (a path, or a name in scenes/)")
    seed: int = static(0, "seed of everything: same seed, same results")
    num_drones: int = static(16, "drones stepped in parallel, each in its own world")
    total_steps: int = static(32_000, "environment steps, all drones together (rounded up to whole chunks)")
    random_steps: int = static(1_000, "uniform random actions first, and replay filled before updates (Table 4)")
    replay_size: int = static(100_000, "replay transitions, all drones together (Table 4)")
    iters_per_chunk: int = static(50, "vectorised env steps per jitted call: the logging granularity")
    eval_every: int = static(5, "chunks between evaluations (and checkpoints)")
    eval_episodes: int = static(16, "deterministic evaluation episodes, in parallel")
    # Generalisation beside training: corridors the policy is not trained on, flown at every
    # evaluation with the run's env config (training.program.scene_evaluations).
    eval_scenes: tuple[str, ...] = static((), "scenes also flown at every evaluation: files, names in scenes/ or "
                                              "suites (a folder of scenes/, or any folder of .toml files)")
    best_on: str = static("scene", "the best checkpoint by the evaluation of 'scene' (the training scene) or of "
                                   "'eval_scenes' (their mean; not with a suite for evaluation only)")
    keep_checkpoints: int = static(3, "checkpoints kept in checkpoints/last")
    checkpoint_replay: bool | None = static(None, "checkpoints hold the replay; null: when it is at most 64 MiB")
    # RLPD's symmetric sampling (Ball et al. 2023): prior data beside online data in every
    # batch. The scripted expert (envs/expert.py) flies them from training's own starts; they
    # are drawn again from the seed at every start and resume, never saved.
    demos: int = static(0, "expert episodes flown into a demonstration buffer at the start; 0: none")
    demo_ratio: float = static(0.5, "with demos: the fraction of each batch's windows drawn from them")
    # The Aerial Gym recipe (Kulkarni & Alexis 2024): the frame is encoded once when acting and
    # the replay holds the latent, so the learner never runs a CNN.
    encoder: str | None = static(None, "multimodal: a trained depth encoder (the --out of python -m jaxuav.encoder "
                                       "train), or 'auto' (the encoder cache's for this camera, trained into it "
                                       "first if it has none); the agent learns on its latent and the state. null "
                                       "(or 'end_to_end'): the paper's end-to-end CNN")
    # XLA's GPU compiler fuses matrix products into Triton kernels and autotunes each: 29 s of
    # the camera default's 99 s chunk compile, and its chunks 1.36x faster than with cuBLAS
    # (docs/results.md, "The camera default's cold start, split by program").
    gemm: str = static("triton", "training's matrix products on a GPU: 'triton' (XLA's Triton GEMM fusions) or "
                                 "'cublas' (library calls: a shorter cold compile, slower chunks); the CPU "
                                 "ignores it")
    env: EnvConfig = section(EnvConfig, "the environment")
    net: NetworkConfig = section(NetworkConfig, "the actor and critic networks")
    sac: SACConfig = section(SACConfig, "soft actor-critic (algo = 'sac')")
    ppo: PPOConfig = section(PPOConfig, "proximal policy optimisation (algo = 'ppo')")
    dagger: DaggerConfig = section(DaggerConfig, "DAgger: the scripted expert labels the states flown")
    curriculum: CurriculumConfig = section(CurriculumConfig, "a pool family's obstacle count, rising with training "
                                                             "success")

    def __post_init__(self):
        if self.encoder == END_TO_END:  # the CNN's own name; null in the config the run records
            object.__setattr__(self, "encoder", None)
        F.check(self)

    def problems(self) -> list[str]:
        """The run's own ranges and what no single section can check alone."""
        out = []
        for name in ("num_drones", "total_steps", "iters_per_chunk", "eval_every", "eval_episodes",
                     "keep_checkpoints"):
            if getattr(self, name) < 1:
                out.append(f"{name} = {getattr(self, name)}: expected >= 1")
        for name in ("random_steps", "replay_size", "demos"):
            if getattr(self, name) < 0:
                out.append(f"{name} = {getattr(self, name)}: expected >= 0")
        # jax.random.PRNGKey keeps 32 bits of a seed (2**32 would silently be seed 0 again), and
        # the evaluation's key is seed + 1,000,003 (training.runner): 2**31 leaves room for both.
        if not 0 <= self.seed < 2**31:
            out.append(f"seed = {self.seed}: expected an integer in [0, 2**31)")
        if self.algo not in ALGOS:
            out.append(f"algo = {self.algo!r}: expected 'sac' or 'ppo'")
        if self.gemm not in GEMMS:
            out.append(f"gemm = {self.gemm!r}: expected 'triton' or 'cublas'")
        if out:
            return out
        multimodal = self.env.obs == "multimodal"
        cam = self.env.camera
        if self.encoder is not None and not multimodal:
            out.append(f"encoder = {self.encoder!r} with env.obs = {self.env.obs!r}: an encoder reads camera "
                       "frames (set env.obs = 'multimodal', or encoder = null)")
        if self.encoder is not None and (self.net.share_critic_cnn or self.net.actor_reads_critic_cnn):
            out.append(f"encoder = {self.encoder!r}: the agent has no CNN, so net.share_critic_cnn and "
                       "net.actor_reads_critic_cnn must be false")
        if multimodal and self.encoder is None and min(cam.height, cam.width) < CNN_MIN_SIDE:
            out.append(f"env.camera = {cam.height} x {cam.width}: too small for the paper's CNN (Table 1), "
                       f"which needs a height and width of at least {CNN_MIN_SIDE}")
        if self.net.share_critic_cnn and not multimodal and self.encoder is None:
            out.append(f"net.share_critic_cnn = true with env.obs = {self.env.obs!r}: only the multimodal "
                       "critics have a CNN to share (set net.share_critic_cnn = false)")
        if self.best_on not in ("scene", "eval_scenes"):
            out.append(f"best_on = {self.best_on!r}: expected 'scene' or 'eval_scenes'")
        elif self.best_on == "eval_scenes" and not self.eval_scenes:
            out.append("best_on = 'eval_scenes' with no eval_scenes: name the scenes to choose the best checkpoint on")
        if self.algo == "ppo":
            return out + self._ppo_problems()  # SAC's fields below are not read
        if self.sac.burn_in > 0 and self.net.arch != "gtrxl":
            out.append(f"sac.burn_in = {self.sac.burn_in}: only the GTrXL agent has a history to burn in "
                       f"(net.arch = {self.net.arch!r}); use 0")
        if self.dagger.imitation_only and self.net.actor_reads_critic_cnn:
            out.append("dagger.rl = false with net.actor_reads_critic_cnn = true: pure imitation trains no critic, "
                       "so the CNN the actor reads would stay at its initialisation (set one of them otherwise)")
        if self.demos and not 0.0 < self.demo_ratio < 1.0:
            out.append(f"demo_ratio = {self.demo_ratio}: expected in (0, 1), a share of each batch beside "
                       "online data")
        if out:
            return out  # derive() below would fail on them less clearly
        d = derive(self)
        if self.demos and not 1 <= d.demo_batch < self.sac.batch_size:
            out.append(f"demo_ratio = {self.demo_ratio}: {d.demo_batch} of sac.batch_size = "
                       f"{self.sac.batch_size} windows from the demonstrations; expected at least one of "
                       "each kind")
        per_drone = self.replay_size // self.num_drones
        if per_drone < d.sequence_length + 1:
            out.append(f"replay_size = {self.replay_size}: holds {per_drone} steps per drone, fewer than a "
                       f"sampled sequence of {d.sequence_length} plus one")
        if d.window > self.env.max_steps:
            out.append(f"sac.window = {self.sac.window}: longer than an episode (env.max_steps = "
                       f"{self.env.max_steps}), so every window would span episodes it cannot attend across")
        if self.sac.batch_size > self.replay_size:
            out.append(f"sac.batch_size = {self.sac.batch_size}: more windows than the replay holds "
                       f"transitions (replay_size = {self.replay_size})")
        return out

    def _ppo_problems(self) -> list[str]:
        """What PPO (agents/ppo.py, training/ppo_program.py) cannot run: SAC's replay-side
        aids, its critics' options, and sizes that do not split into whole rollouts and
        minibatches."""
        out = []
        refused = (
            ("demos", self.demos, self.demos > 0, "demonstrations fill SAC's replay; PPO learns from its own "
                                                  "rollouts (set demos = 0)"),
            ("dagger.weight", self.dagger.weight, self.dagger.on, "DAgger's labels train SAC's actor (set "
                                                                  "dagger.weight = 0)"),
            ("net.share_critic_cnn", "true", self.net.share_critic_cnn, "PPO has no twin critics to share a CNN"),
            ("net.actor_reads_critic_cnn", "true", self.net.actor_reads_critic_cnn, "PPO has no twin critics' CNN"),
            ("net.critic_layer_norm", "true", self.net.critic_layer_norm, "it is the Q critics' option; PPO's "
                                                                          "value network has none"),
        )
        out += [f"{name} = {value} with algo = 'ppo': {why}" for name, value, bad, why in refused if bad]
        t, rollout = self.ppo.rollout_steps, self.ppo.rollout_steps * self.num_drones
        if self.iters_per_chunk % t:
            out.append(f"iters_per_chunk = {self.iters_per_chunk}: expected a multiple of ppo.rollout_steps = {t} "
                       "(a chunk is whole PPO iterations)")
        if rollout % self.ppo.minibatch_size:
            out.append(f"ppo.minibatch_size = {self.ppo.minibatch_size}: expected a divisor of the rollout's "
                       f"ppo.rollout_steps x num_drones = {rollout} transitions")
        elif self.net.arch == "gtrxl" and self.ppo.minibatch_size % t:
            out.append(f"ppo.minibatch_size = {self.ppo.minibatch_size}: expected a multiple of ppo.rollout_steps = {t} "
                       "(GTrXL-PPO replays whole rollouts of drones from their memories)")
        return out


@dataclass(frozen=True)
class Derived:
    """What the config's sections fix together (`derive`)."""

    window: int  # steps per learning window: eta for GTrXL, 1 for the memoryless MLP
    sequence_length: int  # records per replayed sample: burn-in + window + n_step lookahead
    replay_capacity: int  # rows per drone of the time-major replay
    env_steps_per_chunk: int  # env steps (all drones) of one jitted chunk
    iterations: int  # vectorised env steps, rounded up to whole chunks
    chunks: int  # jitted chunks of the whole run
    episode_capacity: int  # rows of a chunk's episode log: an env step ends at most one episode a drone
    demo_batch: int  # windows of each batch drawn from the demonstrations (0 without)
    network: NetworkSpec  # the networks' shapes
    ppo_minibatches: int = 0  # PPO: minibatches of each epoch over a rollout (0 with SAC)


def derive(cfg: TrainConfig, observation_size=None, action_size: int = 3) -> Derived:
    """The derived sizes of a run, in one place. `observation_size` is the env's (an int or a
    dict with 'state' and, for a camera, 'image'); by default the corridor env's for `cfg.env`.

    The GTrXL's memory length is the SAC window eta (paper 5.1: both 16), or with PPO
    `ppo.memory`; its feed-forward width 4 d_model (the usual Transformer ratio; the paper
    does not give it)."""
    window = cfg.sac.window if cfg.net.arch == "gtrxl" else 1
    sequence_length = cfg.sac.burn_in + window + cfg.sac.n_step
    chunk = cfg.iters_per_chunk * cfg.num_drones
    iterations = -(-cfg.total_steps // chunk) * cfg.iters_per_chunk
    if observation_size is None:
        # With an encoder the agent reads a latent beside the state: no image reaches it.
        multimodal = cfg.env.obs == "multimodal" and cfg.encoder is None
        image_hw = (cfg.env.camera.height, cfg.env.camera.width) if multimodal else None
    else:
        image = observation_size.get("image") if isinstance(observation_size, dict) else None
        image_hw = tuple(image) if image is not None else None
    mem_len = cfg.ppo.memory if cfg.algo == "ppo" else cfg.sac.window
    network = NetworkSpec(net=cfg.net, image_hw=image_hw, mem_len=mem_len,
                          ff_dim=4 * cfg.net.gtrxl.d_model, action_dim=action_size)
    return Derived(
        window=window,
        sequence_length=sequence_length,
        replay_capacity=max(cfg.replay_size // cfg.num_drones, sequence_length + 1),
        env_steps_per_chunk=chunk,
        iterations=iterations,
        chunks=iterations // cfg.iters_per_chunk,
        # iters_per_chunk env steps of every drone (PPO's too: its rollouts are whole chunks of
        # them), each ending at most one episode a drone: no chunk can fill the log past it.
        episode_capacity=cfg.num_drones * cfg.iters_per_chunk,
        demo_batch=round(cfg.demo_ratio * cfg.sac.batch_size) if cfg.demos else 0,
        network=network,
        ppo_minibatches=cfg.ppo.rollout_steps * cfg.num_drones // cfg.ppo.minibatch_size if cfg.algo == "ppo" else 0,
    )


# The sizes and aids that reached 90% eval success on env1 on one GPU (docs/results.md,
# "Learning env1, sensor only"; docs/DESIGN.md "The gpu preset is the measured recipe"). n_step 10, not
# eq. 13's one step: GTrXL-SAC reached 90% within 5 minutes in seeds 0-2 at 10 (H100: 175, 100
# and 100 s), in 2 of 3 at 1; MLP-SAC in 2 of 3 at 10, none at 1.
_GPU = dict(
    num_drones=1024, total_steps=4_000_000, random_steps=20_480, replay_size=2_000_000,
    iters_per_chunk=50, eval_every=2, eval_episodes=64, env=dict(spread_starts=0.5),
    sac=dict(batch_size=512, window=16, grad_updates_per_step=4, reward_scale=10.0, n_step=10),
)

# GTrXL-SAC on the 2-core CPU, the default before `cpu`: reward_scale 10 as in the gpu recipe
# (at 1, `python train.py` ended passing env1's first obstacle in 0 of 16 eval episodes,
# hovering to the time limit; at 10, in 16 of 16). 32,000 steps: the 2-core CPU took 6 min 44 s
# to 7 min 47 s. n_step 10, not eq. 13's one step: over seeds 0-2 the final policy passed two
# obstacles in each seed; at n_step 1, seed 1 passed the first obstacle in 1 of 16 episodes.
# Its update costs 164 ms on the 2-core CPU (docs/results.md, "Where a CPU training step goes"):
# 32,000 env steps are 2,000 updates, too few to reach the goal.
_CPU_GTRXL = dict(
    num_drones=16, total_steps=32_000, random_steps=1_000, replay_size=40_000,
    iters_per_chunk=50, eval_every=5, eval_episodes=16,
    sac=dict(batch_size=64, window=8, grad_updates_per_step=1, learning_rate=6e-4, reward_scale=10.0,
             n_step=10),
)

_CPU_PPO = dict(
    algo="ppo", num_drones=64, total_steps=163_840, iters_per_chunk=64, eval_every=5, eval_episodes=16,
    net=dict(arch="mlp"), ppo=dict(rollout_steps=64, minibatch_size=256, epochs=4),
)

PRESETS: dict[str, dict[str, Any]] = {
    # The default of `python train.py` (docs/results.md, "The default CPU run"): MLP-SAC with 16
    # expert episodes beside online data, half of every batch (RLPD's ratio), 4 updates a step,
    # layer-normalised critics (RLPD, DroQ), a learning rate halved every 8,000 updates (24,000
    # in the run), gamma 0.995 and n-step 20 (a horizon past the window) and 80% of the training
    # episodes started at rest along the corridor. On the 2-core CPU its final evaluation
    # reached the goal in 16 of 16 episodes in seeds 0, 6, 7 and 8, each of which helped choose
    # some of its settings (seed 0 the demonstrations; 6-8, flown without them, the horizon and
    # the spread starts), and in seeds 15, 16 and 17, which chose none. Without the
    # demonstrations, at gamma 0.99, n-step 10 and the paper's start every seed tried stopped
    # at the window (2 of 4 obstacles); with these settings the final evaluation passed 3 of 4
    # in seeds 12 and 13 and reached the goal in seed 14 (seeds 6-11 chose them). With plain
    # critics one of three seeds ended at 81%; at a constant rate
    # the deterministic policy kept falling back from 100% to 0% for an evaluation (seed 4: at 4
    # of its last 12, the last two among them).
    # MLP, not GTrXL-SAC: a GTrXL-SAC update costs 164 ms on the 2-core CPU against 10 ms, so
    # in 10 minutes only the MLP gets the updates that reach the goal (GTrXL-SAC with the same
    # demonstrations passed 3 of 4 obstacles at its last evaluation in seeds 0-2, 7.5 minutes).
    "cpu": F.merge(_CPU_GTRXL, dict(
        total_steps=96_000, demos=16, net=dict(arch="mlp", critic_layer_norm=True), env=dict(spread_starts=0.8),
        sac=dict(grad_updates_per_step=4, lr_schedule="exponential", lr_decay_steps=8_000, gamma=0.995,
                 n_step=20))),
    # GTrXL-SAC on the CPU (`--agent gtrxl` there).
    "cpu_gtrxl": _CPU_GTRXL,
    "gpu": _GPU,
    # MLP-SAC at the gpu recipe with 16 updates a step: 90% within 5 minutes in seeds 0-2 (H100:
    # 83.9, 37.1 and 57.5 s, 1.0-1.6M env steps), where at 4 seeds 0 and 1 did and seed 2
    # stalled before the S-curve for 7.5M env steps. Its update is cheap beside the env step
    # (about 0.45 ms against 9 ms on an H200), so replaying each transition four times as
    # often cost little: 3.3-3.6e4 env steps/s, evaluations included. GTrXL-SAC keeps the gpu
    # preset's 4, the setting measured for it.
    "gpu_mlp": F.merge(_GPU, dict(net=dict(arch="mlp"), sac=dict(grad_updates_per_step=16))),
    # The gpu recipe with the camera, cut to fit one card: 300,000 uint8 frames of 144 x 256 are
    # 10.3 GiB of replay. One CNN for both twin critics (DrQ's, not Table 2's one each): 1.52x
    # the env steps a second (657 against 432 on an H100), and its 10-minute run reached 100%
    # eval success at 470 s, where the twins' own CNNs passed at most 3 obstacles. n_step stays
    # 1: at 10 the camera agent passed at most 0.27 obstacles in 10 minutes. cnn_chunk stays 1:
    # all at once the chunk ran 1.57x faster on an H100, but with 13.9 GiB of temporaries where
    # 1 needs 1.1 (XLA's plan, beside 10.3 GiB of replay and state).
    # The camera agent on a frozen encoder's latent (docs/results.md, "The encoder camera agent
    # with the aids"): the gpu recipe, whose update runs no CNN, with the sensor agent's aids
    # and the observer it was measured with. On an H200 it reached 90% at 409,600 env steps
    # and ended at 100% (seed 0), where the same agent without the aids touched 75% and fell
    # to 27%, and gpu_images reached 100% within 10 minutes in seeds 0 and 1, seed 0's later
    # evaluations falling back to 0%.
    # Its replay holds latents, not frames: 2M transitions fit any card that fits the gpu preset.
    "gpu_encoder": F.merge(_GPU, dict(
        demos=64, encoder="auto", env=dict(obs="multimodal", observer=0.3), net=dict(critic_layer_norm=True))),
    "gpu_images": dict(
        num_drones=256, total_steps=4_000_000, random_steps=20_480, replay_size=300_000,
        iters_per_chunk=50, eval_every=2, eval_episodes=64,
        env=dict(obs="multimodal", spread_starts=0.5), net=dict(share_critic_cnn=True),
        sac=dict(batch_size=32, window=16, grad_updates_per_step=4, reward_scale=10.0, n_step=1),
    ),
    # MLP-PPO on the CPU (`--set algo=ppo`; `--agent gtrxl` for GTrXL-PPO): Table 3's
    # coefficients, 64 drones flying rollouts of 64 decisions, one PPO iteration a chunk.
    "cpu_ppo": _CPU_PPO,
    # PPO at the gpu preset's 1,024 drones, 16 minibatches of 64 rollouts each (4,096 transitions;
    # Table 3's 256 would be 256 gradient steps an epoch): sized by arithmetic, not yet measured.
    "gpu_ppo": F.merge(_CPU_PPO, dict(
        num_drones=1024, total_steps=4_000_000, iters_per_chunk=64, eval_every=2, eval_episodes=64,
        ppo=dict(minibatch_size=4096))),
    "paper": dict(
        num_drones=1, total_steps=200_000, random_steps=1_000, replay_size=100_000,
        iters_per_chunk=200, eval_every=10, eval_episodes=8,
        sac=dict(batch_size=256, window=16, grad_updates_per_step=1, learning_rate=6e-4),
    ),
    "paper_images": dict(
        num_drones=1, total_steps=200_000, random_steps=1_000, replay_size=100_000,
        iters_per_chunk=200, eval_every=10, eval_episodes=8, env=dict(obs="multimodal"),
        sac=dict(batch_size=256, window=16, learning_rate=1e-4, lr_schedule="exponential"),
    ),
}

FIELDS = F.paths(TrainConfig)  # every field's dotted path


def preset(name: str = "cpu", **overrides) -> TrainConfig:
    """A named preset, with `overrides` (nested dicts for sections) merged over it."""
    if name not in PRESETS:
        raise ConfigError([f"unknown preset {name!r} (known: {', '.join(PRESETS)})"])
    merged = F.merge(F.merge(F.to_dict(TrainConfig()), PRESETS[name]), overrides)
    return F.build(TrainConfig, merged)


def default_preset(backend: str, obs: str | None = None, arch: str | None = None, algo: str | None = None,
                   end_to_end: bool = False) -> str:
    """The preset a run takes when none is named: on the CPU, cpu (sensor, MLP-SAC) or
    cpu_gtrxl (GTrXL-SAC, or a camera); on a GPU backend gpu_encoder (multimodal; gpu_images
    with `end_to_end`, the paper's CNN asked for), gpu_mlp (sensor, MLP-SAC) or gpu (sensor,
    GTrXL-SAC). With algo 'ppo', cpu_ppo or gpu_ppo."""
    if algo == "ppo":
        return "gpu_ppo" if backend == "gpu" else "cpu_ppo"
    if backend != "gpu":
        return "cpu_gtrxl" if arch == "gtrxl" or obs == "multimodal" else "cpu"
    if obs == "multimodal":
        return "gpu_images" if end_to_end else "gpu_encoder"
    return "gpu_mlp" if arch == "mlp" else "gpu"


def resolve(backend: str, name: str | None, flags: dict, sets: list[str]) -> tuple[str, TrainConfig]:
    """The preset and config of a run as `train.py` builds them: preset `name`, or where None
    the backend's `default_preset` for the observation, network and algorithm asked for,
    then the config flags (`preset`'s overrides, e.g. {'seed': 1, 'env': {'obs': ...}}), then
    `sets` (`--set path=value`, `override`). A `set` of env.obs, net.arch or algo picks the
    default preset as the flags do: the cpu preset's MLP-SAC with demonstrations is no
    PPO or camera config."""
    ask = lambda section, field: (flags.get(section) or {}).get(field)  # noqa: E731
    cnn = asks_for_cnn(sets)
    chosen = name or default_preset(backend, ask("env", "obs"), ask("net", "arch"), assigned(sets, "algo"), cnn)
    cfg = override(preset(chosen, **flags), sets)
    again = default_preset(backend, cfg.env.obs, cfg.net.arch, cfg.algo, cnn)
    if name is None and again != chosen:
        chosen = again
        cfg = override(preset(chosen, **flags), sets)
    return chosen, cfg


def asks_for_cnn(assignments: list[str]) -> bool:
    """Whether `--set encoder=end_to_end` (or null) asks for the paper's CNN, and so for the
    preset sized for images (`default_preset`'s `end_to_end`)."""
    named = any(a.partition("=")[0].strip() == "encoder" for a in assignments)
    return named and assigned(assignments, "encoder") in (None, END_TO_END)


def assigned(assignments: list[str], path: str):
    """The value the last `path=value` of `assignments` (`--set`) gives `path`, parsed as
    `override` parses it; None where none names it. For choosing a preset before the
    overrides are applied to it."""
    value = None
    for a in assignments:
        key, _, raw = a.partition("=")
        if key == path:
            try:
                value = json.loads(raw)
            except json.JSONDecodeError:
                value = raw
    return value


def to_dict(cfg: TrainConfig) -> dict:
    """The config as config.json holds it, with its schema version."""
    return {"schema": SCHEMA, **F.to_dict(cfg)}


def to_json(cfg: TrainConfig) -> str:
    return json.dumps(to_dict(cfg), indent=1, sort_keys=True)


def from_dict(d: dict, where: str = "config") -> TrainConfig:
    """A config from config.json's dict (or a checkpoint's metadata): this schema, or an
    earlier one migrated (`migrate`); anything else refused in one line naming `where`."""
    if not isinstance(d, dict):
        raise ConfigError([f"{where}: expected a table of config fields, got {type(d).__name__}"])
    schema = d.get("schema", 1)
    if schema == 1:
        d = migrate(d)
    elif schema != SCHEMA:
        raise ConfigError([f"{where}: config schema {schema!r} is not one this version reads "
                           f"(1 or {SCHEMA}); it was written by another version of jaxuav"])
    body = {k: v for k, v in d.items() if k != "schema"}
    try:
        return F.build(TrainConfig, body)
    except ConfigError as e:
        raise ConfigError([f"{where}: {p}" for p in e.problems]) from None


# Schema 1 (flat, before the tree) -> schema 2 paths. `image_hw` splits in two; the old
# `spread_starts`, `rewards` and `max_episode_steps` move into env.
_V1_PATHS = {
    "agent": "net.arch", "obs": "env.obs", "max_episode_steps": "env.max_steps",
    "spread_starts": "env.spread_starts", "rewards": "env.rewards",
    "d_model": "net.gtrxl.d_model", "num_heads": "net.gtrxl.num_heads", "num_layers": "net.gtrxl.num_layers",
    "scan_layers": "net.gtrxl.scan_layers", "mlp_hidden": "net.mlp_hidden", "dtype": "net.dtype",
    "cnn_chunk": "net.cnn_chunk", "cnn_conv": "net.cnn_conv", "share_critic_cnn": "net.share_critic_cnn",
    "actor_reads_critic_cnn": "net.actor_reads_critic_cnn",
}


def migrate(old: dict) -> dict:
    """A schema-1 config dict (flat fields, as config.json held them before the tree) as a
    schema-2 one. Fields it does not know are kept where they were, so that building the
    config then refuses them by name."""
    new: dict = {"schema": SCHEMA}

    def put(path: str, value):
        node = new
        *heads, leaf = path.split(".")
        for h in heads:
            node = node.setdefault(h, {})
        node[leaf] = value

    for k, v in old.items():
        if k == "image_hw":
            if not (isinstance(v, (list, tuple)) and len(v) == 2):
                raise ConfigError([f"image_hw = {v!r}: expected [height, width]"])
            put("env.camera.height", v[0])
            put("env.camera.width", v[1])
        elif k in _V1_PATHS:
            put(_V1_PATHS[k], v)
        else:
            put(k, v)
    return new


def override(cfg: TrainConfig, assignments: list[str]) -> TrainConfig:
    """Apply `path=value` strings (`sac.gamma=0.98`, `env.camera.height=128`; values parsed as
    JSON when they can be, a whole section as an object: `sac={"gamma": 0.98}` sets only the
    fields it names). An unknown path is refused with the nearest known ones."""
    d = F.to_dict(cfg)
    for a in assignments:
        if "=" not in a:
            raise ConfigError([f"override {a!r}: expected FIELD=VALUE"])
        key, raw = a.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        if key in _V1_PATHS or key == "image_hw":
            new = "env.camera.height and env.camera.width" if key == "image_hw" else _V1_PATHS[key]
            raise ConfigError([f"unknown field {key!r}: it is {new} now"])
        d = F.set_path(d, key, value, FIELDS)
    return F.build(TrainConfig, d)


def help_text() -> str:
    """Every field's path, type, default, static/dynamic mark and meaning: `train.py --help`."""
    rows = F.describe(TrainConfig)
    w_path = max(len(r[0]) for r in rows)
    w_type = max(len(r[1]) for r in rows)
    lines = []
    for path, type_, default, kind, doc in rows:
        mark = "S" if kind == F.STATIC else "D"
        lines.append(f"  {path:<{w_path}}  {type_:<{w_type}}  {mark}  = {default}  {doc}")
    return "\n".join(lines)


def check_chunks(cfg: TrainConfig) -> None:
    """Refuse a new run whose first chunk would be longer than the whole run: one jitted chunk
    cannot be stopped by Ctrl-C or a time limit once it runs. (A saved run is not refused
    for it: its chunks are what it was trained with.)"""
    chunk = derive(cfg).env_steps_per_chunk
    if chunk <= cfg.total_steps:
        return
    if cfg.algo == "ppo":
        t_len, n = cfg.ppo.rollout_steps, cfg.num_drones
        most = cfg.total_steps // n // t_len * t_len
        if most < t_len:
            raise ConfigError([f"total_steps = {cfg.total_steps:,}: fewer than one rollout of ppo.rollout_steps = "
                               f"{t_len} decisions by num_drones = {n} drones; raise total_steps to at least "
                               f"{t_len * n:,} or lower num_drones to at most {max(cfg.total_steps // t_len, 1)}"])
        raise ConfigError([f"iters_per_chunk = {cfg.iters_per_chunk}: one chunk is {chunk:,} env steps "
                           f"({n} drones a step), more than total_steps = {cfg.total_steps:,}; use at most "
                           f"{most} (a multiple of ppo.rollout_steps = {t_len})"])
    if cfg.total_steps < cfg.num_drones:
        raise ConfigError([f"total_steps = {cfg.total_steps:,}: fewer than one vectorised step of num_drones = "
                           f"{cfg.num_drones} drones; raise total_steps to at least {cfg.num_drones} or lower "
                           f"num_drones"])
    raise ConfigError([f"iters_per_chunk = {cfg.iters_per_chunk}: one chunk is {chunk:,} env steps "
                       f"({cfg.num_drones} drones a step), more than total_steps = {cfg.total_steps:,}; use at most "
                       f"{cfg.total_steps // cfg.num_drones}"])


def replace_steps(cfg: TrainConfig, total_steps: int) -> TrainConfig:
    """The same run with another total (the one field a resume may change: it shapes nothing)."""
    return dataclasses.replace(cfg, total_steps=total_steps)
