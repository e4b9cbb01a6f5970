"""CorridorEnv: the paper's POMDP (section 4.1) as a brax `Env`, one drone per call.

    env = CorridorEnv("scenes/env1.toml", EnvConfig(obs="multimodal"))   # or envs.make("env1", obs="multimodal")
    env = AutoReset(env)                       # fresh start/layout after every episode end
    state = jax.vmap(env.reset)(keys)          # N drones, each in its own world
    state = jax.jit(jax.vmap(env.step))(state, actions)

    benv = brax.envs.training.wrap(ForBrax(env), episode_length=200)   # brax's own wrappers
    state = benv.reset(keys)                   # batched by brax's VmapWrapper

Auto reset, ours or brax's. `AutoReset` (what `jaxuav.training` uses) starts every episode
afresh, a new start jitter and, for a family scene, a new layout, drawn from a key it carries;
the state where `done` is set keeps the episode's last observation (a truncated transition
bootstraps from it, the replay stores it) and the next step is the reset (its action void);
physics and reset are selected before the camera renders, once a step; the step limit is
`EnvConfig.max_steps`. brax's `envs.training.wrap` (VmapWrapper, EpisodeWrapper,
AutoResetWrapper: what brax's PPO and SAC build) needs `ForBrax(env)`, which keeps the
episode in `pipeline_state` where brax's reset restores it. brax's reset restores the state
each drone's first `reset` drew, for the whole run: the same start and the same layout,
episode after episode (for `random.toml`, one layout per drone; for `spread_starts`, one start
per drone). The state where `done` is set already holds that first observation, so the
episode's last one is lost, and the step limit is the wrapper's `episode_length`
(`info['truncation']` = 1 there, `done` = 1; `max_steps` is not applied). Use `AutoReset` for
training on fresh layouts and starts and wherever a truncated episode must bootstrap from its
last observation; `ForBrax` for brax's agents and tools, which build their wrappers
themselves. `dt` is the decision period in seconds.

Observation (paper eq. 22-23): `{'state': f32[10]}` = [p (3), v (3), q (4, w first)] (S1);
multimodal adds `'image': uint8[H, W]`, the forward depth camera in grayscale (S2). Sensor
mode renders nothing. With an `encoder` (a frozen image -> latent function, e.g. a pretrained
`jaxuav.encoder` autoencoder's `encode`), a multimodal observation is `{'state': f32[10 +
latent]}`: S1 followed by the latent of the frame, which is rendered and encoded inside the
step and never leaves it. With `EnvConfig.normalize_state` (default on) p and v are scaled to
about [-1, 1] by the corridor size and v_max: the paper feeds raw values, but a 48-unit tanh
layer saturates at p_y = 40 m; set it off to be literal.

With `privileged=True` (for an asymmetric critic, `net.critic_obs = 'privileged'`) every
observation also holds `'privileged': f32[PRIVILEGED_SIZE]`, what the simulator knows and a
real drone does not: the true S1 (no sensor noise, no latency) followed by the clearance
(distance to the nearest surface, minus the drone's radius) at each of `PROBES`, points on a
grid ahead of the drone, clipped to [-PROBE_RANGE / 5, PROBE_RANGE] and divided by
PROBE_RANGE. Any obstacle kind, wall or layout reads the same way, at no image's cost.
With dynamics randomisation on (`EnvConfig.dynamics.active`) it ends with the episode's
draw, `DYNAMICS_PRIVILEGED` floats more: each factor less 1 (mass, inertia x 3, thrust, torque,
motor lag, drag; 0 for the nominal drone), then the constant wind and the gust now, in
m/s over v_max (0 where the wind exerts no force), so a critic can tell a heavy drone or a
headwind from a poor action.

Dynamics and sensor models (`EnvConfig.dynamics`, `sim/randomize.py`; `EnvConfig.sensors`,
`sim/sensors.py`), zero by default: each drone's reset draws its own mass, inertia, rotor
coefficients, motor lag, drag and wind from its reset key (the PID keeps the nominal model),
kept in `info` for the episode, and the observation goes through depth noise and holes
(before the grayscale), state noise and delay lines of `obs_latency` and `action_latency`
decisions (`info['command']` is the command flown). A zero section adds no `info` key and
no operation, so the default program is the one without them.

Action (paper eq. 24): the velocity command [vx, vy, vz] in m/s; values beyond
[-v_max, v_max] are clipped per axis by the PID (`control`). The agents' tanh-squashed
Gaussian already emits m/s (networks scale by `action_limit`, here v_max). With
`EnvConfig.unit_actions` an action is in [-1, 1] per axis and the command is v_max times
it (what a policy of brax's agents emits): `action_limit` is then 1, the agents and the
expert emit unit actions, and the flight is the one of the m/s command v_max * action,
bit for bit.

Reward (paper eqs. 25-30; `jaxuav/envs/rewards.py`), each term in `metrics['reward/r1'..'reward/r5']`:
    r1 = 2 (1 + n_p / N_b) when obstacle n_p (1-based, counted in the order their far edges
         are crossed) is passed, i.e. the drone crosses its far y edge for the first time;
         in a pool's layout N_b and the passes count the obstacles it holds
         (`Layout.obstacle_present`), not those parked behind the back wall
    r2 = ||p_t - p_{t-1}|| / ||d||, d = (0, goal_y, start_z), the goal point as the paper
         writes it (`RewardParams.r2_progress` = 1: the decrease of ||p - d|| instead)
    r3 = 0.03 v_y if v_y > 0 else -0.1
    r4 = -0.1 if ||v|| < v_min else 0
    r5 = -2 on collision (and on a non-finite action or state, see Episode)
plus an optional safety penalty (off by default) when the clearance to the obstacles falls
below d_safe (paper eq. 31's safety margin over obstacles i = 1..N_b; that clearance is the
episode's `min_clearance`, always reported). `info['clearance']` is the distance to the
nearest surface, walls, floor and ceiling included: what a collision is measured by.

Episode (paper eq. 31, Table 3): collision with any world geom (floor, ceiling and walls
included), leaving the corridor backwards (behind `back_y`) or the altitude band
[z_min, z_max], or a tilt beyond `attitude_limit` terminates (no bootstrap); crossing goal_y
is success and terminates; `max_steps` decisions truncate (bootstrap). Every physics substep
is checked, so a 0.2 s decision cannot tunnel through a 0.2 m wall, and the first substep
with an event ends the episode there: the terminal state is the drone at that substep (at
the contact, not 0.2 s of flight past it), the reward scores the flight up to it, and a
contact or limit in the same substep as the goal crossing is a failure.
`done` is termination or truncation; `info['truncation']` says which, as in brax. An action
whose shape is not (3,) is refused when `step` is traced.

A non-finite action, or a drone state (p, v, q, w, motors, integrators) or observation that
stops being finite, terminates too, as a failure (`metrics['episode/non_finite']`): without
this a NaN fails every comparison above, so the episode would fly on as NaN until it was
truncated and bootstrapped from. Its terminal state is the drone before the decision (finite
observation, finite reward: r5's crash penalty), so nothing NaN reaches the replay or the
next reset.

Collision is exact, not MJX contacts: the drone is a sphere, and every static geom is a
plane, box, capsule or sphere with an exact signed distance, so "touching" is
`min_g sdf_g(p) < radius`; tests check it against MuJoCo's `mj_collision`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State, Wrapper
from flax import struct

from jaxuav.sim import camera as cam
from jaxuav.fields import check, dynamic, section, static
from jaxuav.sim import flight
from jaxuav.sim.flight import INTEGRATORS, flight_params, with_observer
from jaxuav.sim import randomize as rnd
from jaxuav.sim import scene as sc
from jaxuav.sim import sensors as sens
from jaxuav.sim.geometry import quat_to_euler
from jaxuav.envs.rewards import REWARD_TERMS, RewardParams, reward_terms


OBS_MODES = ("sensor", "multimodal")
# The privileged observation's probes: offsets (m, world frame) from the drone, 6 ranges ahead
# (the corridors run along +y) by 3 x 3 across, out to about 1.5 s of flight at 2.5 m/s; the
# lateral and vertical spread spans a 1.4 m opening with the drone in any part of it.
PROBES = np.array([(x, y, z) for y in (0.5, 1.0, 1.5, 2.0, 3.0, 4.0) for x in (-0.8, 0.0, 0.8)
                   for z in (-0.6, 0.0, 0.6)], np.float32)
PROBE_RANGE = 2.5  # m: clearances beyond it read as 1
# `info` keys of a curriculum's cap on a pool's drawn count (`CorridorEnv.reset`, training/curriculum.py):
# the cap the next reset draws under, which the curriculum raises, and the cap this episode's
# layout was drawn under, which only a reset sets.
MOST_OBSTACLES = "most_obstacles"
DRAWN_UNDER = "drawn_under"
PRIVILEGED_SIZE = 10 + len(PROBES)  # without dynamics randomisation
DYNAMICS_PRIVILEGED = 8 + 3 + 3  # the draw's factors, the wind and the gust


@dataclass(frozen=True)
class EnvConfig:
    """The environment's config section (`env`): observation, episode rules, rewards.

    The physics (airframe, rotor, PID gains, time steps) is not configured here: it comes
    from the scene's world (`flight.flight_params`), or from `CorridorEnv(..., flight=...)`.
    The integrator and the PID's disturbance observer are configured here: choices of how
    the drone is flown (speed against accuracy; robustness to the mass and wind its PID does
    not know), not properties of the drone.
    """

    obs: str = static("sensor", "'sensor' (state only, paper 5.1.1) or 'multimodal' (state + depth image, 5.1.2)")
    camera: cam.Camera = section(cam.Camera, "the forward depth camera (multimodal only)")
    integrator: str = static("RK4", "MuJoCo integrator of the flight: 'RK4' (accurate: docs/DESIGN.md) or 'Euler' "
                                    "(less accurate, one dynamics evaluation a substep instead of four: a program "
                                    "that compiles faster)")
    observer: float = static(0.0, "time constant (s) of the PID's disturbance observer, which trims the errors of an "
                                  "unknown mass and wind (sim/control.py); 0: none, the cascade as in the paper")
    max_steps: int = static(200, "decisions per episode before truncation (paper Table 3)")
    z_band: tuple[float, float] | None = static(None, "(z_min, z_max) altitude band; null: the corridor's floor to ceiling")
    attitude_limit: float = dynamic(float(np.deg2rad(60.0)), "tilt (rad) past which an episode terminates (loss of control)")
    normalize_state: bool = static(True, "scale p and v to about [-1, 1] by the corridor size and v_max (false: raw, as the paper)")
    unit_actions: bool = static(False, "actions in [-1, 1] per axis, scaled by v_max to the velocity command, and the "
                                       "agents' in [-1, 1] (false: m/s, as paper eq. 24)")
    # Obstacles behind such a start count as passed, so r1 keeps each obstacle's own index
    # and no pass is paid twice. Evaluation always starts at the paper's start.
    spread_starts: float = static(0.0, "fraction of training episodes started at rest at a random clear point "
                                        "between start and goal (an exploration aid; 0: the paper)")
    rewards: RewardParams = section(RewardParams, "reward coefficients of paper eqs. 25-30")
    dynamics: rnd.DynamicsNoise = section(rnd.DynamicsNoise, "dynamics randomisation and wind, drawn per episode "
                                                             "(zero: the nominal drone in still air)")
    sensors: sens.SensorNoise = section(sens.SensorNoise, "sensor models: depth noise and holes, state noise, "
                                                          "latency (zero: ideal sensors)")

    def __post_init__(self):
        check(self)

    def problems(self) -> list[str]:
        out = []
        if self.obs not in OBS_MODES:
            out.append(f"obs = {self.obs!r}: expected 'sensor' or 'multimodal'")
        if self.integrator not in INTEGRATORS:
            out.append(f"integrator = {self.integrator!r}: expected one of {', '.join(map(repr, INTEGRATORS))}")
        if not (np.isfinite(self.observer) and self.observer >= 0.0):
            out.append(f"observer = {self.observer}: expected a time constant >= 0 s (0: none)")
        if self.max_steps < 1:
            out.append(f"max_steps = {self.max_steps}: expected >= 1")
        if not 0.0 <= self.spread_starts <= 1.0:
            out.append(f"spread_starts = {self.spread_starts}: expected a fraction in [0, 1]")
        if self.z_band is not None and not self.z_band[0] < self.z_band[1]:
            out.append(f"z_band = {list(self.z_band)}: expected z_min < z_max")
        return out


@struct.dataclass
class EpisodeStats:
    """Running statistics of the current episode (final at the step where done is set)."""

    steps: jax.Array
    ret: jax.Array
    path_length: jax.Array
    min_clearance: jax.Array
    passed: jax.Array
    success: jax.Array
    collision: jax.Array
    non_finite: jax.Array

    @classmethod
    def zeros(cls):
        f = jnp.float32(0.0)
        # A finite "no geom seen yet" clearance keeps metrics JSON-safe and NaN checks quiet.
        return cls(steps=jnp.int32(0), ret=f, path_length=f, min_clearance=jnp.float32(1e3),
                   passed=jnp.int32(0), success=f, collision=f, non_finite=f)


ACTION_SHAPE = (3,)

# `info` keys of brax's training wrappers (AutoResetWrapper's first state, EpisodeWrapper's
# episode sums), under which a bare CorridorEnv's episodes would be wrong: see `ForBrax`.
BRAX_TRAINING_KEYS = ("first_pipeline_state", "first_obs", "episode_metrics", "episode_done")


def check_action_shape(action, unit: bool = False) -> None:
    """Raise ValueError unless `action` (one drone's, inside any vmap) has shape (3,); `unit`:
    the env takes unit actions (`EnvConfig.unit_actions`), which the message says.

    A static check, run when `step` is traced: (1,) and () would otherwise broadcast to all
    three axes without a word, and (2,), (4,) or (3, 1) fail deep in the PID with a message
    that never names the action.
    """
    shape = tuple(jnp.shape(action))
    if shape != ACTION_SHAPE:
        units = "in [-1, 1], times v_max" if unit else "in m/s"
        raise ValueError(f"CorridorEnv.step: action has shape {shape}, expected {ACTION_SHAPE} "
                         f"(vx, vy, vz {units}: the velocity command of paper eq. 24)")


def _all_finite(*xs):
    """One bool: every element of every array in `xs` (pytrees allowed) is finite."""
    leaves = [x for x in jax.tree.leaves(xs) if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def _where(c, a, b):
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)


class CorridorEnv(Env):
    """The corridor POMDP for one drone; vmap `reset`/`step` over drones.

    `scene_or_world` is a path, a `scene.Scene` or a compiled `scene.World`. `encoder`, for a
    multimodal config: an object with `latent` (int) and `encode(image uint8[H, W]) ->
    f32[latent]`, a pure function with its parameters fixed (frozen: nothing trains them).
    """

    def __init__(self, scene_or_world, config: EnvConfig | None = None, flight: flight.FlightParams | None = None,
                 encoder=None, privileged: bool = False):
        if isinstance(scene_or_world, sc.World):
            world = scene_or_world
        elif isinstance(scene_or_world, sc.Scene):
            world = sc.compile(scene_or_world)
        else:
            world = sc.load_world(sc.scene_path(scene_or_world))
        self.world = world
        self.config = config = EnvConfig() if config is None else config
        # An explicit `flight` is taken whole, its integrator included; its observer must be
        # the config's, which evaluation reports as what was flown.
        self.flight = fp = with_observer(flight_params(world, integrator=config.integrator),
                                         config.observer) if flight is None else flight
        if fp.observer != (config.observer > 0):
            raise ValueError(f"env.observer = {config.observer} but the FlightParams given fly "
                             f"{'with' if fp.observer else 'without'} the disturbance observer: pass "
                             "flight.with_observer(flight, env.observer)")
        if encoder is not None and config.obs != "multimodal":
            raise ValueError(f"an image encoder needs env.obs = 'multimodal', not {config.obs!r}: only a "
                             "camera has frames to encode")
        self.encoder = encoder
        self.privileged = bool(privileged)
        c = world.corridor
        self.z_band = config.z_band if config.z_band is not None else (0.0, c.height)
        self.goal = np.array([0.0, c.goal_y, c.start[2]], np.float32)  # d of eq. 26
        self.decision_dt = float(fp.decision_dt)

    def replace_config(self, **changes) -> "CorridorEnv":
        """The same compiled world under an `EnvConfig` with `changes` (e.g. the training
        aid `spread_starts`), without compiling the scene again."""
        fp = self.flight if "integrator" not in changes else self.flight.replace(integrator=changes["integrator"])
        fp = fp if "observer" not in changes else with_observer(fp, changes["observer"])
        return CorridorEnv(self.world, dataclasses.replace(self.config, **changes), fp, self.encoder, self.privileged)

    def with_privileged(self, privileged: bool) -> "CorridorEnv":
        """The same compiled world with or without the privileged entry (an evaluation,
        which flies the actor alone, needs none)."""
        if privileged == self.privileged:
            return self
        return CorridorEnv(self.world, self.config, self.flight, self.encoder, privileged)

    # ------------------------------------------------------------------ brax Env API

    @property
    def observation_size(self):
        size = self._sensed_size()
        if self.privileged:
            size["privileged"] = (PRIVILEGED_SIZE + DYNAMICS_PRIVILEGED * self.config.dynamics.active,)
        return size

    def _sensed_size(self) -> dict:
        """The shapes of what the drone's own sensors give (the actor's observation)."""
        if self.encoder is not None:
            return {"state": (10 + int(self.encoder.latent),)}
        size = {"state": (10,)}
        if self.config.obs == "multimodal":
            size["image"] = (self.config.camera.height, self.config.camera.width)
        return size

    @property
    def action_size(self) -> int:
        return 3

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def v_max(self) -> float:
        """The PID's speed limit per axis, m/s: commands beyond it are clipped."""
        return float(self.flight.v_max)

    @property
    def dt(self) -> float:
        """Seconds between decisions: one `step` flies K physics substeps of `flight.sim_dt`."""
        return self.decision_dt

    @property
    def action_scale(self) -> float:
        """Metres a second of velocity command per unit of action: v_max with
        `unit_actions`, else 1 (the action is the command)."""
        return self.v_max if self.config.unit_actions else 1.0

    @property
    def action_limit(self) -> float:
        """The bound of each axis of a useful action, where the agents' tanh squashes to: 1
        with `unit_actions`, else v_max m/s (the PID clips what lies beyond)."""
        return 1.0 if self.config.unit_actions else self.v_max

    def command(self, action):
        """The velocity command [vx, vy, vz] (m/s, before the PID's clipping) of an action."""
        command = jnp.asarray(action, jnp.float32)
        return command * jnp.float32(self.v_max) if self.config.unit_actions else command

    def reset(self, rng, most_obstacles=None) -> State:
        """A fresh episode; `most_obstacles` (an int32, a curriculum's level) caps a pool
        family's drawn count, and is kept in `info['most_obstacles']` so that `AutoReset`
        draws every later layout under the same cap, and in `info['drawn_under']`, which
        tells this episode's cap when a curriculum has raised the next one."""
        return self.observe(self.reset_physics(rng, most_obstacles))

    def step(self, state: State, action) -> State:
        brax_keys = sorted(k for k in BRAX_TRAINING_KEYS if k in state.info)
        if brax_keys:
            # Refused where it is traced: under brax's AutoResetWrapper every episode after
            # the first would fly on from a stale `info` (its layout, statistics and step
            # count), and EpisodeWrapper would read this env's own truncation as termination.
            raise ValueError(f"CorridorEnv.step: the state carries brax training-wrapper keys {brax_keys}, but brax's "
                             "AutoResetWrapper restores only pipeline_state and obs and this env keeps its episode in "
                             "info: wrap ForBrax(env) instead (brax.envs.training.wrap(ForBrax(env), episode_length=...))")
        return self.observe(self.step_physics(state, action))

    # ------------------------------------------------------------------ pieces

    def reset_physics(self, rng, most_obstacles=None) -> State:
        """A fresh episode without its observation (see `observe`): new layout and start,
        the layout's count capped by `most_obstacles` (`reset`)."""
        k_layout, k_start, k_spread = jax.random.split(rng, 3)
        world, c = self.world, self.world.corridor
        if most_obstacles is not None and not world.is_pool:
            raise ValueError(f"most_obstacles: scene {world.scene.name!r} draws no pool ([pool] table), so it has no "
                             "obstacle count to cap")
        layout = world.sample_layout(k_layout, most_obstacles)
        jitter = jnp.asarray(c.start_jitter, jnp.float32)
        start = jnp.asarray(c.start, jnp.float32) + jitter * jax.random.uniform(k_start, (3,), minval=-1.0, maxval=1.0)
        if self.config.spread_starts > 0.0:
            start = self._spread_start(k_spread, layout, start)
        drone = flight.init_drone_state(world, layout, start, params=self.flight)
        # Obstacles already behind the start are passed (none for the paper's start); a
        # pool's parked obstacles, behind the back wall, are not in the corridor.
        if world.is_pool:
            passed = jnp.sum(layout.obstacle_present & (layout.obstacle_y[:, 1] < start[1])).astype(jnp.int32)
        else:
            passed = jnp.sum(layout.obstacle_y[:, 1] < start[1]).astype(jnp.int32)
        zero = jnp.float32(0.0)
        info = {
            "layout": layout,
            "first": jnp.float32(1.0),
            "truncation": zero,
            "command": jnp.zeros(3, jnp.float32),
            "clearance": self.clearance(layout, start),
            "episode": EpisodeStats.zeros().replace(passed=passed),
        }
        if most_obstacles is not None:
            info[MOST_OBSTACLES] = info[DRAWN_UNDER] = jnp.asarray(most_obstacles, jnp.int32)
        if self.config.dynamics.active or self.config.sensors.active:
            # fold_in, not another split of `rng`: the default draws above stay what they were.
            info.update(self._reset_models(jax.random.fold_in(rng, 1)))
        return State(pipeline_state=drone, obs={}, reward=zero, done=zero,
                     metrics=self._metrics(jnp.zeros(5), info["episode"], zero, zero), info=info)

    def _reset_models(self, key) -> dict:
        """The episode state of the dynamics and sensor models (`info` keys, present only
        where a model is on): 'dynamics' (the episode's `randomize.DynamicsDraw`), 'gust'
        (the OU gust velocity), 'noise_key' (the drone's key for per-step draws),
        'action_delay' and 'obs_delay' (delay lines; the observation's is filled with the
        episode's first observation by `observe`)."""
        dyn, sn = self.config.dynamics, self.config.sensors
        k_draw, k_gust, k_noise = jax.random.split(key, 3)
        out = {}
        if dyn.active:
            out["dynamics"] = rnd.draw(k_draw, dyn)
            out["gust"] = rnd.initial_gust(k_gust, dyn)
        if dyn.gust > 0.0 or sn.random:
            out["noise_key"] = k_noise
        if sn.action_latency:
            out["action_delay"] = jnp.zeros((sn.action_latency, 3), jnp.float32)
        if sn.obs_latency:
            dtypes = {"state": jnp.float32, "image": jnp.uint8}
            out["obs_delay"] = {k: jnp.zeros((sn.obs_latency,) + tuple(v), dtypes[k])
                                for k, v in self._sensed_size().items()}
        return out

    def _spread_start(self, key, layout, start, candidates: int = 16, margin: float = 0.3):
        """With probability `spread_starts`, a uniform point of the corridor box between the
        start and the goal whose clearance exceeds `margin` (the first of `candidates` draws
        that does); otherwise, or if no draw is clear, `start`."""
        c = self.world.corridor
        k_use, k_points = jax.random.split(key)
        half_w = 0.5 * c.width - margin
        lo = jnp.array([-half_w, c.start[1], self.z_band[0] + margin], jnp.float32)
        hi = jnp.array([half_w, c.goal_y - margin, self.z_band[1] - margin], jnp.float32)
        points = jax.random.uniform(k_points, (candidates, 3), minval=lo, maxval=hi)
        clear = self.clearance(layout, points) > margin
        pick = points[jnp.argmax(clear)]
        use = jax.random.bernoulli(k_use, self.config.spread_starts) & jnp.any(clear)
        return jnp.where(use, pick, start)

    def clearance(self, layout, p):
        """Distance [...] from the drone's surface to the nearest static geom (< 0: touching)."""
        return jnp.min(self._surface_distances(layout, p), axis=-1)

    def _surface_distances(self, layout, p):
        return self.world.sdf(layout, p) - self.world.drone_radius

    def _obstacle_clearance(self, distances, layout):
        """Eq. 31's clearance: to the obstacles only (the walls, floor and ceiling are not
        among its i = 1..N_b, nor a pool's parked obstacles); 1e3 m in a corridor without
        obstacles."""
        obstacles = distances[..., sc.NUM_WALLS:]
        if self.world.is_pool:
            present = layout.obstacle_present[sc.geom_obstacle(self.world.obstacle_spans)]
            obstacles = jnp.where(present, obstacles, 1e3)
        return jnp.min(obstacles, axis=-1) if obstacles.shape[-1] else jnp.full(distances.shape[:-1], 1e3)

    def step_physics(self, state: State, action) -> State:
        """Advance one decision (K substeps) and score it; `obs` is left for `observe`.

        A non-finite action or flight ends the episode as a failure (`_end_non_finite`) with
        the drone as it was before the decision, the last state known finite, so neither the
        observation nor the replay nor the next reset sees a NaN; the episode's path,
        clearance and passes stay those of the flight up to it. A finite step is
        `fly_and_score`'s, unchanged.
        """
        check_action_shape(action, self.config.unit_actions)
        stepped, non_finite = self.fly_and_score(state, action)
        failed = self._end_non_finite(
            stepped.replace(pipeline_state=state.pipeline_state,
                            info={**stepped.info, "command": jnp.zeros(3, jnp.float32),
                                  "clearance": state.info["clearance"],
                                  "episode": state.info["episode"].replace(steps=stepped.info["episode"].steps)}))
        return _where(non_finite, failed, stepped)

    def fly_and_score(self, state: State, action):
        """One decision as flown, with no guard against NaN: (the stepped state, whether
        anything in it is not finite). `step_physics` is this wherever the flag is False."""
        cfg, world, rp = self.config, self.world, self.config.rewards
        info = state.info
        layout = info["layout"]
        chosen = command = self.command(action)
        models = {}
        if cfg.sensors.action_latency:
            command, models["action_delay"] = sens.delay(info["action_delay"], chosen)
        plant = None
        if cfg.dynamics.active:
            plant, dyn_info = self._plant(info)
            models.update(dyn_info)
        drone, trace = flight.fly_substeps(world, layout, state.pipeline_state, command, self.flight, plant)

        # Every substep is checked, and the first one that ends the episode ends it there: a
        # drone that touches an obstacle stops at the contact instead of flying on through it
        # for the rest of the decision, and reaching the goal before a later contact is success.
        dist = self._surface_distances(layout, trace.pos)  # [K, G]
        nearest = jnp.min(dist, axis=-1)
        hit = nearest < 0.0
        y, z = trace.pos[:, 1], trace.pos[:, 2]
        lo, _ = world.bounds
        # The far end (y > length) is never a failure: scene.load keeps goal_y <= length.
        out = (z < self.z_band[0]) | (z > self.z_band[1]) | (y < lo[1])
        upset = flight.tilt_of(trace.quat) > cfg.attitude_limit
        failed = hit | out | upset
        event = failed | (y >= world.goal_y)
        terminated = jnp.any(event)
        k = jnp.where(terminated, jnp.argmax(event), event.shape[0] - 1)
        collision, success = hit[k], terminated & ~failed[k]
        drone = jax.lax.cond(terminated, lambda: flight.at_substep(world, layout, drone, trace, k, self.flight),
                             lambda: drone)
        flown = jnp.arange(event.shape[0]) <= k
        clear = jnp.min(jnp.where(flown, nearest, jnp.inf))
        clear_obstacles = jnp.min(jnp.where(flown, self._obstacle_clearance(dist, layout), jnp.inf))

        p_prev = flight.position(state.pipeline_state)
        p = flight.position(drone)
        v = flight.velocity(drone)

        ep = info["episode"]
        terms, passed = reward_terms(rp, layout.obstacle_y, ep.passed, p_prev, p, v, collision, self.goal,
                                     world.drone_radius, layout.obstacle_present if world.is_pool else None)
        safety = jnp.where(clear_obstacles < rp.d_safe, rp.safety_penalty, 0.0)
        reward = jnp.sum(terms) + safety

        steps = ep.steps + 1
        truncated = (steps >= cfg.max_steps) & ~terminated
        done = terminated | truncated
        ep = EpisodeStats(
            steps=steps,
            ret=ep.ret + reward,
            path_length=ep.path_length + jnp.linalg.norm(p - p_prev),
            min_clearance=jnp.minimum(ep.min_clearance, clear_obstacles),
            passed=passed,
            success=success.astype(jnp.float32),
            collision=collision.astype(jnp.float32),
            non_finite=jnp.float32(0.0),
        )
        info = {
            **info,
            **models,
            "first": jnp.float32(0.0),
            "truncation": truncated.astype(jnp.float32),
            "command": command,
            "clearance": clear,
            "episode": ep,
        }
        stepped = state.replace(
            pipeline_state=drone,
            obs={},
            reward=reward.astype(jnp.float32),
            done=done.astype(jnp.float32),
            metrics={**state.metrics,
                     **self._metrics(terms, ep, truncated.astype(jnp.float32),
                                     (ep.steps - 1) * self.decision_dt + (k + 1) * self.flight.sim_dt)},
            info=info,
        )

        # NaN fails every comparison above, so a non-finite flight raises no event and would
        # fly on as NaN to the step limit. It is checked over the substeps flown (an event
        # before it ends the episode as that event) and on the drone handed on (its motors, u
        # and integrators are the decision's end).
        flown_finite = (jnp.all(jnp.isfinite(trace.pos), -1) & jnp.all(jnp.isfinite(trace.vel), -1)
                        & jnp.all(jnp.isfinite(trace.quat), -1) & jnp.all(jnp.isfinite(trace.rates), -1))
        # A delayed action is checked when chosen: it ends the episode then, not decisions later.
        non_finite = (~_all_finite(chosen, command) | jnp.any(flown & ~flown_finite)
                      | ~_all_finite(drone.data.qpos, drone.data.qvel, drone.motor, drone.u, drone.pid))
        return stepped, non_finite

    def _plant(self, info):
        """(the drone as flown this decision, a `flight.Plant`; the info keys it advances:
        the gust and the noise key)."""
        dyn, fp = self.config.dynamics, self.flight
        out = {}
        gust, key = info["gust"], info.get("noise_key")
        if dyn.gust > 0.0:
            key, k_gust = jax.random.split(key)
            out["noise_key"] = key
        else:
            k_gust = None
        wind = None
        if dyn.windy:
            wind, out["gust"] = rnd.wind_forces(dyn, info["dynamics"], gust, k_gust, fp.sim_dt, fp.substeps)
        return rnd.as_flown(fp, info["dynamics"], wind), out

    def _end_non_finite(self, s: State) -> State:
        """`s` ended as a non-finite failure: terminated (not truncated), success and
        collision 0, `episode/non_finite` 1, and its reward replaced by r5's crash penalty.

        The crash penalty because a state that is not finite is a lost vehicle, as a crash is:
        no cheaper a way out of an episode than hitting a wall (a policy gains nothing by
        reaching it), and finite, so the critic's target stays finite. `s.info['episode']`
        holds the statistics to end with, its return not yet counting this step; `s.reward`
        is discarded.
        """
        rp = self.config.rewards
        penalty = jnp.asarray(rp.collision_penalty, jnp.float32)
        terms = jnp.zeros(len(REWARD_TERMS), jnp.float32).at[REWARD_TERMS.index("r5")].set(penalty)
        f0, f1 = jnp.float32(0.0), jnp.float32(1.0)
        ep = s.info["episode"]
        ep = ep.replace(ret=ep.ret + penalty, success=f0, collision=f0, non_finite=f1)
        return s.replace(reward=penalty, done=f1, metrics={**s.metrics, **self._metrics(terms, ep, f0, f0)},
                         info={**s.info, "truncation": f0, "episode": ep})

    def _metrics(self, terms, ep: EpisodeStats, truncated, flown_s):
        """The episode's metrics after a decision; `flown_s` is its time up to the substep
        the decision ended at (the goal crossing's, not the decision's end). A step updates
        these keys of `state.metrics` and keeps the rest (a wrapper's own, brax's 'reward')."""
        m = {f"reward/{n}": terms[i] for i, n in enumerate(REWARD_TERMS)}
        m.update({
            "episode/return": ep.ret,
            "episode/success": ep.success,
            "episode/collision": ep.collision,
            "episode/non_finite": ep.non_finite,
            "episode/timeout": truncated,
            "episode/steps": ep.steps.astype(jnp.float32),
            "episode/time_to_goal": jnp.where(ep.success > 0, flown_s, 0.0).astype(jnp.float32),
            "episode/path_length": ep.path_length,
            "episode/min_clearance": ep.min_clearance,
            "episode/obstacles_passed": ep.passed.astype(jnp.float32),
        })
        return m

    def state_scaling(self) -> tuple[np.ndarray, np.ndarray]:
        """(offset, scale), [10] each, of S1 as the agent reads it: ([p, v, q] - offset) / scale
        in float32. With `normalize_state`, p relative to the corridor's centre in units of its
        half width, half length (to goal_y) and half height, and v in units of v_max, each
        about [-1, 1]; without, the identity (zeros and ones)."""
        offset, scale = np.zeros(10), np.ones(10)
        if self.config.normalize_state:
            c = self.world.corridor
            half = 0.5 * c.goal_y
            offset[:3] = [0.0, half, 0.5 * c.height]
            scale[:3] = [0.5 * c.width, half, 0.5 * c.height]
            scale[3:6] = self.v_max
        return offset, scale

    def state_obs(self, drone):
        """S1 = [p, v, q] (paper eq. 22), scaled by `state_scaling`."""
        return self._scaled_s1(flight.position(drone), flight.velocity(drone), flight.quaternion(drone))

    def _scaled_s1(self, p, v, q):
        s1 = jnp.concatenate([p, v, q])
        offset, scale = (jnp.asarray(a, jnp.float32) for a in self.state_scaling())
        return ((s1 - offset) / scale).astype(jnp.float32)

    def observe(self, state: State) -> State:
        """Fill `obs` from the drone state: S1, and in multimodal mode the camera image,
        through the sensor models of `EnvConfig.sensors` (state noise on S1, depth noise
        before the grayscale conversion, the observation's latency)."""
        drone = state.pipeline_state
        sn = self.config.sensors
        info = state.info
        if sn.random:
            k_state, k_depth, k_next = jax.random.split(info["noise_key"], 3)
            info = {**info, "noise_key": k_next}
            state = state.replace(info=info)
            p, v, q = sens.noisy_state(k_state, flight.position(drone), flight.velocity(drone),
                                       flight.quaternion(drone), sn)
            obs = {"state": self._scaled_s1(p, v, q)}
        else:
            obs = {"state": self.state_obs(drone)}
        if self.config.obs == "multimodal":
            spec = self.config.camera
            depth = cam.render_depth(self.world, state.info["layout"], flight.position(drone),
                                     flight.quaternion(drone), spec)
            if sn.depth_active:
                depth = sens.noisy_depth(k_depth, depth, sn, spec.max_range)
            image = cam.to_grayscale(depth, spec.max_range)
            if self.encoder is None:
                obs["image"] = image
            else:
                obs["state"] = jnp.concatenate([obs["state"], self.encoder.encode(image).astype(jnp.float32)])
        # S1 is finite wherever the drone is (`step_physics` ends an episode before it is
        # not); the latent of an encoder is not, so a non-finite vector ends the episode here,
        # zeroed so that no NaN reaches the networks. A finite one passes unchanged.
        finite = _all_finite(obs["state"])
        obs["state"] = jnp.where(finite, obs["state"], 0.0)
        if sn.obs_latency:
            # An episode's first observation fills the line: before it there was nothing to see.
            line = _where(state.info["first"] > 0, sens.delay_line(obs, sn.obs_latency), state.info["obs_delay"])
            obs, line = sens.delay(line, obs)
            state = state.replace(info={**state.info, "obs_delay": line})
        if self.privileged:  # the simulator's own knowledge: no noise, no delay
            obs = {**obs, "privileged": self.privileged_obs(drone, state.info)}
        state = state.replace(obs=obs)
        ep = state.info["episode"]
        failed = self._end_non_finite(state.replace(info={**state.info, "episode": ep.replace(ret=ep.ret - state.reward)}))
        return _where(finite, state, failed)

    def privileged_obs(self, drone, info):
        """f32[observation_size['privileged']]: the true S1 (scaled as `state_obs`), the
        clipped, scaled clearance at each of `PROBES`, and under dynamics randomisation the
        episode's draw, wind and gust (module docstring)."""
        clear = self.clearance(info["layout"], flight.position(drone) + jnp.asarray(PROBES))
        probes = jnp.clip(clear, -0.2 * PROBE_RANGE, PROBE_RANGE) / PROBE_RANGE
        parts = [self.state_obs(drone), probes.astype(jnp.float32)]
        if self.config.dynamics.active:
            d = info["dynamics"]
            factors = jnp.stack([d.mass, *d.inertia, d.thrust, d.torque, d.motor_tau, d.drag]) - 1.0
            # Without drag on the wind (`windy` false) a drawn wind pushes nothing: it reads 0.
            wind, gust = (d.wind, info["gust"]) if self.config.dynamics.windy else (jnp.zeros(3), jnp.zeros(3))
            parts += [factors, wind / self.v_max, gust / self.v_max]
        return jnp.concatenate(parts)

    def euler(self, state: State):
        return quat_to_euler(flight.quaternion(state.pipeline_state))


class AutoReset(Wrapper):
    """Starts a fresh episode on the step after one ends; works for any brax `Env`.

    The state where `done` is set still holds the episode's last observation (so a
    truncated transition can bootstrap from it, and a replay stores it); the next `step`
    ignores its action and returns the reset state of a new episode (`info['first'] = 1`,
    reward 0, done 0), drawn from a key carried in `info['reset_key']` — never a cached
    first state, so a family draws a fresh layout and every reset a fresh start. For a
    CorridorEnv, physics and reset are selected before rendering, so the camera runs once a
    step. Adds `info['first']` and, where the env lacks it, `info['truncation']`.

    brax's own `AutoResetWrapper` (under `ForBrax`) restores instead the first state that
    each drone's `reset` drew, for the whole run; see the module docstring for which to use.
    """

    def _mark(self, state: State, first, key) -> State:
        info = dict(state.info)
        info["first"] = jnp.float32(first)
        info.setdefault("truncation", jnp.zeros_like(state.done))
        info["reset_key"] = key
        return state.replace(info=info)

    def reset(self, rng, **kwargs) -> State:
        """The env's reset; `kwargs` (a CorridorEnv's `most_obstacles`) go to it, and the
        env keeps them in `info` for the resets that follow."""
        k_env, k_next = jax.random.split(rng)
        return self._mark(self.env.reset(k_env, **kwargs), 1.0, k_next)

    def step(self, state: State, action) -> State:
        env = self.env
        k_env, k_next = jax.random.split(state.info["reset_key"])
        inner = state.replace(info={k: v for k, v in state.info.items() if k not in ("reset_key",)})
        # Not hasattr: a brax Wrapper forwards attributes, so a wrapped CorridorEnv has
        # step_physics too, and calling it would skip the wrapper's own step.
        split = isinstance(env, CorridorEnv)
        stepped = env.step_physics(inner, action) if split else env.step(inner, action)
        most = state.info.get(MOST_OBSTACLES)  # a curriculum's cap, for every episode after the first
        if most is not None and not split:
            raise TypeError(f"AutoReset: info['{MOST_OBSTACLES}'] needs a CorridorEnv, not a {type(env).__name__}")
        fresh = env.reset_physics(k_env, most) if split else env.reset(k_env)
        # A reset updates the env's metrics too, and keeps the keys a wrapper added.
        fresh = fresh.replace(metrics={**stepped.metrics, **fresh.metrics})
        stepped = self._mark(stepped, 0.0, state.info["reset_key"])
        fresh = self._mark(fresh, 1.0, k_next)
        new = _where(state.done > 0, fresh, stepped)
        return env.observe(new) if split else new


# A step count no episode reaches: `ForBrax` leaves the step limit to brax's EpisodeWrapper.
NO_STEP_LIMIT = int(np.iinfo(np.int32).max)


@struct.dataclass
class EpisodeState:
    """`ForBrax`'s pipeline_state: all of a CorridorEnv episode that a reset replaces.

    drone  CorridorEnv's pipeline_state (`flight.DroneState`)
    info   CorridorEnv's info: 'layout', 'episode' (EpisodeStats), 'command', 'clearance',
           'first' and 'truncation'
    """

    drone: flight.DroneState
    info: dict


class ForBrax(Wrapper):
    """A CorridorEnv as brax's training wrappers expect an env to be:

        env = brax.envs.training.wrap(ForBrax(CorridorEnv(...)), episode_length=200)

    brax's `AutoResetWrapper` starts an episode again by restoring `pipeline_state` and `obs`
    alone, from the `reset` it cached (`info['first_pipeline_state']`, `info['first_obs']`),
    and `EpisodeWrapper` owns the step limit: it sets `info['truncation'] = (steps >=
    episode_length) * (1 - done)`, so that an env's own truncation, at that step or another,
    would read as a termination. CorridorEnv keeps its episode (layout, EpisodeStats with
    the step count, command, clearance) in `info`, where our `AutoReset` resets it and the
    training program, the expert, evaluation and checkpoints read it. So this adapter, not
    the env, moves it: its `pipeline_state` is an `EpisodeState` of the drone and the env's
    info, which brax's reset then restores whole (layout, start and statistics at zero), and
    it flies the env without its `max_steps`, so that `done` is termination alone and
    EpisodeWrapper's `episode_length` is the only truncation. `info` holds the wrappers'
    keys and `truncation`; metrics are updated, never replaced. `metrics['episode/timeout']`
    stays 0 here: a timeout is EpisodeWrapper's `info['truncation']`.

    A step from a state that is already done holds it (reward 0): under `action_repeat` > 1
    EpisodeWrapper steps on past a termination inside one of its steps, and a crashed drone
    must not fly on. `render` draws the depth camera's frames of a trajectory.
    """

    def __init__(self, env: CorridorEnv):
        if not isinstance(env, CorridorEnv):
            raise TypeError(f"ForBrax adapts a CorridorEnv, not a {type(env).__name__}: other brax Envs go to "
                            "brax.envs.training.wrap as they are")
        super().__init__(env.replace_config(max_steps=NO_STEP_LIMIT))
        self._renders = {}

    def reset(self, rng) -> State:
        s = self.env.reset(rng)
        return s.replace(pipeline_state=EpisodeState(s.pipeline_state, s.info),
                         info={"truncation": s.info["truncation"]})

    def step(self, state: State, action) -> State:
        ep = state.pipeline_state
        s = self.env.step(state.replace(pipeline_state=ep.drone, info=ep.info), action)
        stepped = s.replace(pipeline_state=EpisodeState(s.pipeline_state, s.info),
                            info={**state.info, "truncation": s.info["truncation"]})
        return self.hold_done(state, stepped)

    @staticmethod
    def hold_done(state: State, stepped: State) -> State:
        """`stepped`, or `state` itself with reward 0 where it is already done (one drone's)."""
        return _where(state.done > 0, state.replace(reward=jnp.zeros_like(state.reward)), stepped)

    def render(self, trajectory, camera: cam.Camera | None = None) -> list[np.ndarray]:
        """The forward depth camera's grayscale frames, uint8 [H, W], one for each
        `EpisodeState` of `trajectory` (one drone's `pipeline_state`s, brax's convention),
        through `camera` (default: the env's, what a multimodal agent sees)."""
        spec = self.env.config.camera if camera is None else camera
        if spec not in self._renders:
            world = self.env.world

            def frame(drone, layout):
                return cam.render_gray(world, layout, flight.position(drone), flight.quaternion(drone), spec)

            self._renders[spec] = jax.jit(jax.vmap(frame))
        states = list(trajectory)
        if not states:
            return []
        # Stacked on the host: a device stack of each of mjx.Data's leaves costs a dispatch apiece.
        stacked = jax.tree.map(lambda *x: np.stack([np.asarray(v) for v in x]), *states)
        return list(np.asarray(self._renders[spec](stacked.drone, stacked.info["layout"])))

