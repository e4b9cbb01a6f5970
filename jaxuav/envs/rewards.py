"""The paper's reward (section 4.1.3, eqs. 25-30) for one decision, as a pure function.

    r1 = 2 (1 + n_p / N_b) when obstacle n_p (1-based, counted in the order their far edges
         are crossed) is passed, i.e. the drone crosses its far y edge for the first time
    r2 = ||p_t - p_{t-1}|| / ||d||, d = (0, goal_y, start_z), the goal point (eq. 26 as the
         paper writes it), or, with `r2_progress` = 1, (||p_{t-1} - d|| - ||p_t - d||) / ||d||
         (the "continuous function of the distance to the destination" of the paper's prose)
    r3 = 0.03 v_y if v_y > 0 else -0.1
    r4 = -0.1 if ||v|| < v_min else 0
    r5 = -2 on collision

Kept apart from corridor.py so that a config can carry the coefficients without importing
the simulator.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from jaxuav.fields import dynamic

REWARD_TERMS = ("r1", "r2", "r3", "r4", "r5")


@struct.dataclass
class RewardParams:
    """Coefficients of paper eqs. 25-30; the `env.rewards` config section.

    A pytree of dynamic leaves (defaults are the paper's): it is checked when the config tree
    is built, not in `__post_init__`, which runs again on traced leaves under vmap.
    """

    pass_base: float = dynamic(2.0, "r1 = pass_base (1 + n_p / N_b) for the n_p-th obstacle passed (eq. 25)")
    forward_gain: float = dynamic(0.03, "r3 = forward_gain v_y for v_y > 0 (eq. 27)")
    backward_penalty: float = dynamic(-0.1, "r3 for v_y <= 0 (eq. 27)")
    slow_penalty: float = dynamic(-0.1, "r4 when the speed is below v_min (eq. 28)")
    v_min: float = dynamic(0.1, "r4's speed threshold, m/s (eq. 28)")
    collision_penalty: float = dynamic(-2.0, "r5 on collision (eq. 29)")
    safety_penalty: float = dynamic(0.0, "per step closer than d_safe to an obstacle; 0: off (eq. 31's margin)")
    d_safe: float = dynamic(0.3, "the safety margin of eq. 31, m")
    # r2's blend: 0 pays the step length (eq. 26 as written: any motion earns it, so flying
    # back and forth forever is worth 0.0114 / (1 - gamma) on env1); 1 pays the decrease of
    # the distance to the goal point, which sums to the same ~1 over a flight to the goal.
    r2_progress: float = dynamic(0.0, "r2: 0 pays the step length (eq. 26 as written), 1 the progress to the goal")

    def problems(self) -> list[str]:
        out = []
        if not 0.0 <= self.r2_progress <= 1.0:
            out.append(f"r2_progress = {self.r2_progress}: expected a fraction in [0, 1]")
        for name in ("v_min", "d_safe"):
            if getattr(self, name) < 0.0:
                out.append(f"{name} = {getattr(self, name)}: expected >= 0")
        return out


def reward_terms(rp: RewardParams, obstacle_y, passed_before, p_prev, p, v, collision, goal, radius, present=None):
    """[r1, r2, r3, r4, r5] for one decision, and the new pass count.

    `obstacle_y` [N_b, 2] near/far y edges; `present` [N_b] bool, for a pool's layout: the
    obstacles in the corridor, the only ones counted (N_b is then their number); None: all of
    them (the one computation of a scene without a pool). `passed_before` obstacles already rewarded;
    `goal` the point d of eq. 26; `radius` the drone's. An obstacle counts as passed when its
    far edge lies behind p; each is rewarded once, the k-th with 2 (1 + k / N_b). On a
    collision step p is the point of contact, and only obstacles whose far edge lies more than
    `radius` behind it count: the drone cannot be touching those, so an obstacle crossed
    before a crash into a wall or the next obstacle in the same decision is still counted,
    while the one the drone hits as its centre crosses the far edge is not.
    """
    n_b = obstacle_y.shape[0]
    if present is None:
        behind = jnp.sum(obstacle_y[:, 1] < p[1]).astype(jnp.int32)
        clear = jnp.sum(obstacle_y[:, 1] + radius < p[1]).astype(jnp.int32)
        scale = max(n_b, 1)
    else:
        behind = jnp.sum(present & (obstacle_y[:, 1] < p[1])).astype(jnp.int32)
        clear = jnp.sum(present & (obstacle_y[:, 1] + radius < p[1])).astype(jnp.int32)
        scale = jnp.maximum(jnp.sum(present), 1).astype(jnp.float32)
    passed = jnp.maximum(passed_before, jnp.where(collision, clear, behind))
    k = jnp.arange(1, n_b + 1)
    newly = (k > passed_before) & (k <= passed)
    r1 = jnp.sum(jnp.where(newly, rp.pass_base * (1.0 + k / scale), 0.0))
    goal = jnp.asarray(goal, jnp.float32)
    goal_norm = jnp.linalg.norm(goal)
    step = jnp.linalg.norm(p - p_prev)
    progress = jnp.linalg.norm(p_prev - goal) - jnp.linalg.norm(p - goal)
    r2 = ((1.0 - rp.r2_progress) * step + rp.r2_progress * progress) / goal_norm
    r3 = jnp.where(v[1] > 0, rp.forward_gain * v[1], rp.backward_penalty)
    r4 = jnp.where(jnp.linalg.norm(v) < rp.v_min, rp.slow_penalty, 0.0)
    r5 = jnp.where(collision, rp.collision_penalty, 0.0)
    return jnp.stack([r1, r2, r3, r4, r5]).astype(jnp.float32), passed
