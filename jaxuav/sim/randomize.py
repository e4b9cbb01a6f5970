"""Dynamics randomisation: the drone as built and the air it flies in, drawn per episode.

    noise = DynamicsNoise(mass=(-0.2, 0.2), wind=(0.0, 2.0), gust=0.5)   # the `env.dynamics` section
    d = draw(key, noise)                          # one episode's DynamicsDraw (vmap over drones)
    wind, gust = wind_forces(noise, d, gust, key, params.sim_dt, K)   # per substep, N
    plant = as_flown(params, d, wind)             # the drone as flown: a flight.Plant

Domain randomisation in the sense of Tobin et al. 2017 and Peng et al. 2018 (sim-to-real
by training over a distribution of dynamics): every episode flies a drone whose mass,
inertia, rotor coefficients, motor lag and drag differ from the nominal ones by factors
drawn uniformly from the configured ranges, in a wind of its own. The PID keeps the
nominal model (`flight.FlightParams`): its hover feed-forward, mixer and gains are tuned
for the nominal drone, as a real autopilot is tuned for the drone as designed. A heavier
drone therefore sinks under a zero command, and its velocity integrator, which runs only
inside a band of small errors, does not trim it: the PID's disturbance observer
(`env.observer`, `control.py`) does. Only the physics sees the draws (`flight.Plant`,
built by `as_flown`).

Every range is relative, (lo, hi) around 0: a factor 1 + U(lo, hi), so (-0.2, 0.2) is
+-20% and (0.3, 0.3) a fixed +30% (what `eval.py --perturb` flies). Wind is a horizontal
velocity whose speed is U(wind) m/s in a uniform direction, constant for the episode, plus
gusts: an Ornstein-Uhlenbeck velocity per world axis with stationary std `gust` m/s and
correlation time `gust_tau` s, stepped at every physics substep by its exact discretisation
g' = a g + sqrt(1 - a^2) gust n, a = exp(-sim_dt / gust_tau). Per substep rather than per
decision: with a correlation time near the 0.2 s decision period a per-decision gust would
be a staircase at the policy's own rate, which a policy could learn to time; the K normals
of a decision are drawn in one call, so the cost is one small draw a decision. The wind
pushes with `wind_drag` times its velocity (world frame): the rotor drag that AirSim's
face-drag model (`quadrotor`'s linear drag, 0.006 N s/m sideways) leaves out, a few tenths
of N s/m for quadrotors of this size.

All zero by default: then `active` is False and the env draws nothing, so the default
program is the one without randomisation, bit for bit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from jaxuav.fields import check, static
from jaxuav.sim import flight as F

# The relative ranges, by field name: what each factor multiplies.
FACTORS = ("mass", "inertia", "thrust", "torque", "motor_tau", "drag")


@dataclass(frozen=True)
class DynamicsNoise:
    """The `env.dynamics` config section: ranges of the per-episode dynamics draws.

    Static: whether a range is zero picks the program (a zero range draws nothing).
    """

    mass: tuple[float, float] = static((0.0, 0.0), "mass factor 1 + U(lo, hi) (the PID keeps the nominal mass)")
    inertia: tuple[float, float] = static((0.0, 0.0), "inertia factor per body axis 1 + U(lo, hi), on top of the mass's")
    thrust: tuple[float, float] = static((0.0, 0.0), "rotor thrust coefficient C_T factor 1 + U(lo, hi) (eq. 1)")
    torque: tuple[float, float] = static((0.0, 0.0), "rotor torque coefficient C_P factor 1 + U(lo, hi) (eq. 2)")
    motor_tau: tuple[float, float] = static((0.0, 0.0), "motor time constant factor 1 + U(lo, hi)")
    drag: tuple[float, float] = static((0.0, 0.0), "linear drag factor 1 + U(lo, hi), every body axis")
    wind: tuple[float, float] = static((0.0, 0.0), "constant horizontal wind speed U(lo, hi) m/s, uniform direction")
    gust: float = static(0.0, "gust: stationary std (m/s) of an Ornstein-Uhlenbeck wind velocity per world axis")
    gust_tau: float = static(1.0, "gust correlation time, s")
    wind_drag: float = static(0.3, "N s/m of force per m/s of wind (world frame)")

    def __post_init__(self):
        check(self)

    def problems(self) -> list[str]:
        out = []
        for name in FACTORS + ("wind",):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                out.append(f"{name} = {[lo, hi]}: expected lo <= hi")
            elif name != "wind" and not lo > -1.0:
                out.append(f"{name} = {[lo, hi]}: expected lo > -1 (a factor 1 + lo > 0)")
            elif name == "wind" and lo < 0.0:
                out.append(f"wind = {[lo, hi]}: expected speeds >= 0")
        if self.gust < 0.0:
            out.append(f"gust = {self.gust}: expected >= 0")
        if not self.gust_tau > 0.0:
            out.append(f"gust_tau = {self.gust_tau}: expected > 0")
        if self.wind_drag < 0.0:
            out.append(f"wind_drag = {self.wind_drag}: expected >= 0")
        return out

    @property
    def varies(self) -> tuple[str, ...]:
        """The factors whose range is not zero."""
        return tuple(n for n in FACTORS if tuple(getattr(self, n)) != (0.0, 0.0))

    @property
    def windy(self) -> bool:
        return self.wind_drag > 0.0 and (tuple(self.wind) != (0.0, 0.0) or self.gust > 0.0)

    @property
    def active(self) -> bool:
        """Anything to draw: False for the default, which flies the nominal drone in still air."""
        return bool(self.varies) or self.windy

    def replace(self, **changes) -> "DynamicsNoise":
        return dataclasses.replace(self, **changes)


@struct.dataclass
class DynamicsDraw:
    """One episode's draw: factors on the nominal drone, and the constant wind.

    mass, thrust, torque, motor_tau, drag   scalar factors (1: nominal)
    inertia                                 [3] factors on (Ixx, Iyy, Izz)
    wind                                    [3] world-frame wind velocity, m/s (z = 0)
    """

    mass: jax.Array
    inertia: jax.Array
    thrust: jax.Array
    torque: jax.Array
    motor_tau: jax.Array
    drag: jax.Array
    wind: jax.Array


def draw(key, noise: DynamicsNoise) -> DynamicsDraw:
    """One drone's DynamicsDraw for an episode, uniform over `noise`'s ranges (one drone: vmap)."""
    keys = dict(zip(FACTORS + ("wind", "heading"), jax.random.split(key, len(FACTORS) + 2)))

    def factor(name, shape=()):
        lo, hi = getattr(noise, name)
        return 1.0 + jax.random.uniform(keys[name], shape, jnp.float32, lo, hi)

    lo, hi = noise.wind
    speed = jax.random.uniform(keys["wind"], (), jnp.float32, lo, hi)
    heading = jax.random.uniform(keys["heading"], (), jnp.float32, 0.0, 2.0 * math.pi)
    return DynamicsDraw(mass=factor("mass"), inertia=factor("inertia", (3,)), thrust=factor("thrust"),
                 torque=factor("torque"), motor_tau=factor("motor_tau"), drag=factor("drag"),
                 wind=speed * jnp.stack([jnp.cos(heading), jnp.sin(heading), jnp.float32(0.0)]))


def as_flown(params: F.FlightParams, d: DynamicsDraw, wind) -> F.Plant:
    """The drone as flown (`flight.Plant`): `params`' airframe and rotor times the draws,
    under the per-substep wind force `wind` [K, 3]. The mass factor scales the whole
    inertia too (a heavier drone of the same shape), the inertia factors on top of it."""
    af, rotor = params.airframe, params.rotor
    flown = af.replace(mass=af.mass * d.mass, linear_drag=tuple(k * d.drag for k in af.linear_drag))
    ro = rotor.replace(thrust_coefficient=rotor.thrust_coefficient * d.thrust,
                       power_coefficient=rotor.power_coefficient * d.torque,
                       time_constant=rotor.time_constant * d.motor_tau)
    nominal = jnp.stack([jnp.asarray(x, jnp.float32) for x in af.inertia()])
    return F.Plant(airframe=flown, rotor=ro, inertia=nominal * d.mass * d.inertia, wind=wind)


def gust_decay(noise: DynamicsNoise, sim_dt: float) -> float:
    """a = exp(-sim_dt / gust_tau): the OU gust's correlation over one physics substep."""
    return math.exp(-sim_dt / noise.gust_tau)


def initial_gust(key, noise: DynamicsNoise):
    """A gust drawn from its stationary law, N(0, gust^2) per axis, at an episode's start."""
    return noise.gust * jax.random.normal(key, (3,), jnp.float32)


def wind_forces(noise: DynamicsNoise, d: DynamicsDraw, gust, key, sim_dt: float, k: int):
    """(force [k, 3] N, world frame, on the drone at each of a decision's k substeps; the
    gust after them [3]). The gust is the OU process of the module docstring, held over a
    substep at its value at the substep's start."""
    if noise.gust > 0.0:
        a = gust_decay(noise, sim_dt)
        innovations = (noise.gust * math.sqrt(1.0 - a * a)) * jax.random.normal(key, (k, 3), jnp.float32)

        def step(g, e):
            return a * g + e, g

        gust, held = jax.lax.scan(step, gust, innovations)
    else:
        held = jnp.zeros((k, 3), jnp.float32)
    return noise.wind_drag * (d.wind + held), gust
