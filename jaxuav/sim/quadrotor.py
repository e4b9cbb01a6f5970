"""Airframe, rotors and motor model of AirSim's default quadrotor, which the paper flew (3.2).

Body frame: x right, y forward (the camera's and the nose's direction), z up; the world
frame is the corridor's (x right, y along the corridor, z up). SI units throughout.

    Airframe              mass, arm, body box, motor mass, gravity, linear/angular drag
    Rotor                 C_T, C_P, rho, D, max rpm, motor time constant
    Rotor.max_thrust()    F_max = C_T rho n^2 D^4          (paper eq. 1, n in rev/s)
    Rotor.max_torque()    tau_max = C_P rho n^2 D^5 / 2pi  (paper eq. 2)
    rotor_positions(af)   X geometry, (4, 2) body (x, y) of each rotor; ROTOR_SPIN the spins
    motor_step(...)       exact first-order motor lag over one physics step
    wrench(u, af, rotor)  motor commands u in [0, 1]^4 -> body-frame force and torque
    drag(v, w, af)        linear drag force and angular drag torque, body frame
    apply_wrench(d, ...)  body-frame wrench -> `mjx.Data.xfrc_applied` (world frame, at the CoM)

Everything here is elementwise `jnp` (no `@`), like `geometry`: GPU float32 matmuls run on
reduced-precision units by default.

Rotor numbering and spin (AirSim's quad-X order): 0 front-right, 1 rear-left, 2 front-left,
3 rear-right. `ROTOR_SPIN[i] = +1` means the propeller turns counter-clockwise seen from above
(angular velocity along body +z); its aerodynamic reaction torque on the body is then
`-tau_i` about body z. Rotors 0 and 1 turn CCW, 2 and 3 CW, so equal commands give zero yaw
torque.

Drag. AirSim's drag is quadratic per body face, 0.5 rho C_d A v^2 with C_d = 1.3 / 4 and
A dominated by the rotor disks it models as pi D^2 each: top/bottom A = 4 pi D^2 = 0.657 m^2,
sides 4 pi D h (propeller height h = 1 cm) = 0.029 m^2. The design asks for linear drag, so
we use the secant of that quadratic at 1 m/s, the middle of the speed range (v_max = 2 m/s):
k = 0.5 rho C_d A x (1 m/s), i.e. (0.0057, 0.0057, 0.131) N s/m along body (x, y, z) -- the
drag of the rotor disks moving edge-on is small, face-on it is not. Angular drag defaults to
zero (AirSim's is a side effect of its face model and is negligible next to the rate loop).
Both are per-axis, body-frame, and dynamic leaves a user may change.

Not modelled: the rotors' gyroscopic moment G_a of eq. 8 (the rotor speeds are not states
here: thrust and torque follow the command through the lag directly), blade flapping,
ground effect. Wind, and drones that differ from these parameters, are `randomize`'s.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from flax import struct

from jaxuav.sim import geometry as G

# 0 front-right, 1 rear-left, 2 front-left, 3 rear-right (AirSim's quad-X order).
ROTOR_SIGN_X = (1.0, -1.0, -1.0, 1.0)  # sign of each rotor's body x (right)
ROTOR_SIGN_Y = (1.0, -1.0, 1.0, -1.0)  # sign of each rotor's body y (forward)
ROTOR_SPIN = (1.0, 1.0, -1.0, -1.0)  # +1: counter-clockwise seen from above (spin along +z)

_DRAG_CD = 1.3 / 4.0
_RHO = 1.225
_D = 0.2286
_PROP_HEIGHT = 0.01
_K_TOP = 0.5 * _RHO * _DRAG_CD * 4.0 * math.pi * _D * _D  # N s/m at the 1 m/s secant
_K_SIDE = 0.5 * _RHO * _DRAG_CD * 4.0 * math.pi * _D * _PROP_HEIGHT


@struct.dataclass
class Airframe:
    """Rigid-body parameters (AirSim's `MultiRotorParams` defaults).

    The body is a box of `body_box` (x, y, z edge lengths; long side forward) with four motor
    assemblies of `motor_mass` at the ends of arms of `arm_length` in an X. Total mass
    `mass` includes the motors. `linear_drag` (N s/m) and `angular_drag` (N m s/rad) are
    per body axis: drag force = -linear_drag * v_body, torque = -angular_drag * w_body (see
    the module docstring for where the defaults come from). Leaves are dynamic (a user may
    sweep them under jit).
    """

    mass: float = 1.0
    arm_length: float = 0.2275
    body_box: tuple = (0.11, 0.18, 0.04)
    motor_mass: float = 0.055
    gravity: float = 9.81
    linear_drag: tuple = (_K_SIDE, _K_SIDE, _K_TOP)
    angular_drag: tuple = (0.0, 0.0, 0.0)

    def inertia(self):
        """Diagonal inertia (Ixx, Iyy, Izz): box of the remaining mass plus point-mass motors.

        This is AirSim's own construction; the off-diagonal terms vanish by symmetry of the X.
        """
        bx, by, bz = self.body_box
        box_mass = self.mass - 4.0 * self.motor_mass
        r = self.arm_length / math.sqrt(2.0)
        ixx = box_mass / 12.0 * (by * by + bz * bz) + 4.0 * self.motor_mass * r * r
        iyy = box_mass / 12.0 * (bx * bx + bz * bz) + 4.0 * self.motor_mass * r * r
        izz = box_mass / 12.0 * (bx * bx + by * by) + 4.0 * self.motor_mass * 2.0 * r * r
        return (ixx, iyy, izz)

    def weight(self):
        return self.mass * self.gravity


@struct.dataclass
class Rotor:
    """Per-rotor parameters (AirSim's `RotorParams` defaults), identical for the four rotors.

    `max_rpm` is the propeller's maximum speed; the paper's n (omega_max in eqs. 1-2) is in
    revolutions per second, `max_rpm / 60`. `time_constant` is the first-order lag of each
    motor's thrust (and torque) behind its command.
    """

    thrust_coefficient: float = 0.109919  # C_T
    power_coefficient: float = 0.040164  # C_P (C_pow in eq. 2)
    air_density: float = 1.225  # rho, kg/m^3
    diameter: float = 0.2286  # D, m
    max_rpm: float = 6396.667
    time_constant: float = 0.005  # s

    def max_speed(self):
        """n_max in revolutions per second."""
        return self.max_rpm / 60.0

    def max_thrust(self):
        """F_max = C_T rho n^2 D^4 (paper eq. 1 at u = 1): about 4.179 N."""
        n = self.max_speed()
        return self.thrust_coefficient * self.air_density * n * n * self.diameter ** 4

    def max_torque(self):
        """tau_max = C_P rho n^2 D^5 / (2 pi) (paper eq. 2 at u = 1): about 0.0556 N m."""
        n = self.max_speed()
        return self.power_coefficient * self.air_density * n * n * self.diameter ** 5 / (2.0 * math.pi)


def hover_command(airframe: Airframe, rotor: Rotor):
    """The motor command that holds hover: m g / (4 F_max) (about 0.587 by default)."""
    return airframe.mass * airframe.gravity / (4.0 * rotor.max_thrust())


def rotor_positions(airframe: Airframe):
    """Body (x, y) of the four rotors, shape (4, 2): the X at 45 degrees, arm_length out."""
    a = airframe.arm_length / math.sqrt(2.0)
    return jnp.stack([jnp.asarray(ROTOR_SIGN_X) * a, jnp.asarray(ROTOR_SIGN_Y) * a], axis=-1)


def motor_step(motor, command, dt, time_constant):
    """Exact first-order lag over one physics step of length dt, command held constant.

    motor' = (command - motor) / time_constant. Returns (motor at the end of the step, the
    mean of motor over the step). The mean is what the physics step applies (its wrench is
    held constant over the step), so the impulse of each rotor is exact for any dt /
    time_constant -- explicit Euler of the lag would be unstable at dt = 2 time_constant,
    which is the default (0.01 s vs 0.005 s).
    """
    a = jnp.exp(-dt / time_constant)
    b = time_constant / dt * (1.0 - a)
    gap = motor - command
    return command + gap * a, command + gap * b


def rotor_thrusts(u, rotor: Rotor):
    """Per-rotor thrust (N), paper eq. 1: F_i = u_i C_T rho n_max^2 D^4."""
    return u * rotor.max_thrust()


def wrench(u, airframe: Airframe, rotor: Rotor):
    """Motor commands u [..., 4] in [0, 1] -> body-frame (force [..., 3], torque [..., 3]).

    Thrust F_i (eq. 1) along body +z at rotor i's position r_i = (x_i, y_i, 0); rotor
    reaction torque tau_i (eq. 2) about body z, opposite to the spin. Force = (0, 0, sum F_i);
    torque = sum r_i x F_i z + yaw = (sum y_i F_i, -sum x_i F_i, -sum spin_i tau_i).
    """
    a = airframe.arm_length / math.sqrt(2.0)
    f = u * rotor.max_thrust()
    t = u * rotor.max_torque()
    sx = jnp.asarray(ROTOR_SIGN_X, f.dtype)
    sy = jnp.asarray(ROTOR_SIGN_Y, f.dtype)
    sp = jnp.asarray(ROTOR_SPIN, f.dtype)
    total = jnp.sum(f, axis=-1)
    zero = jnp.zeros_like(total)
    force = jnp.stack([zero, zero, total], axis=-1)
    torque = jnp.stack(
        [a * jnp.sum(sy * f, axis=-1), -a * jnp.sum(sx * f, axis=-1), -jnp.sum(sp * t, axis=-1)],
        axis=-1,
    )
    return force, torque


def mix(thrust, torque, airframe: Airframe, rotor: Rotor):
    """X-mixer, the inverse of `wrench`: collective thrust (N) and body torque -> u [..., 4].

    For the symmetric X the four rows of the allocation (sum, sum y_i, -sum x_i, -sum spin_i
    k) are orthogonal with squared norms 4, 4 a^2, 4 a^2, 4 k^2 (k = tau_max / F_max), so the
    inverse is the transpose scaled row by row. The result is not clipped.
    """
    a = airframe.arm_length / math.sqrt(2.0)
    fmax = rotor.max_thrust()
    k = rotor.max_torque() / fmax
    sx = jnp.asarray(ROTOR_SIGN_X)
    sy = jnp.asarray(ROTOR_SIGN_Y)
    sp = jnp.asarray(ROTOR_SPIN)
    tx, ty, tz = torque[..., 0:1], torque[..., 1:2], torque[..., 2:3]
    f = thrust[..., None] / 4.0 + tx * sy / (4.0 * a) - ty * sx / (4.0 * a) - tz * sp / (4.0 * k)
    return f / fmax


def drag(v_body, w_body, airframe: Airframe):
    """Linear drag force and angular drag torque in the body frame (see module docstring)."""
    kl = jnp.asarray(airframe.linear_drag)
    ka = jnp.asarray(airframe.angular_drag)
    return -kl * v_body, -ka * w_body


def quat_integrate(q, w_body, dt):
    """q advanced by a constant body-frame angular velocity for dt: q * exp(w dt / 2)."""
    theta = w_body * (0.5 * dt)
    ang = jnp.sqrt(jnp.sum(theta * theta, axis=-1, keepdims=True))
    # sin(ang)/ang without a 0/0: a Taylor series below 1e-4 rad.
    small = ang < 1e-4
    safe = jnp.where(small, 1.0, ang)
    s = jnp.where(small, 1.0 - ang * ang / 6.0, jnp.sin(safe) / safe)
    dq = jnp.concatenate([jnp.cos(ang), s * theta], axis=-1)
    return G.quat_mul(q, dq)


def apply_wrench(data, body: int, force_body, torque_body, quat):
    """Put a body-frame wrench on `body` as `xfrc_applied` (world frame, at the body's CoM).

    `quat` is the orientation used to rotate the wrench into the world frame. MJX holds
    `xfrc_applied` constant over a physics step (through all four RK4 stages), so a
    body-fixed force is best represented by rotating it with the orientation at the middle
    of the step (`flight` passes that); the drone's CoM is its body origin.
    """
    f = G.quat_rotate(quat, force_body)
    t = G.quat_rotate(quat, torque_body)
    return data.replace(xfrc_applied=data.xfrc_applied.at[body].set(jnp.concatenate([f, t], axis=-1)))
