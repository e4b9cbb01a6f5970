"""The smoke check of a shipped scene in one observation mode (test_smoke.py): reset and two
steps compile under jit and vmap, give the declared shapes and dtypes, and nothing is NaN."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxuav.envs import corridor as E
from jaxuav.sim import camera
from jaxuav.sim import scene as sc

SCENES = sorted(p.stem for p in sc.SCENES_DIR.glob("*.toml"))
SMALL = camera.Camera(height=36, width=64)  # the same kernel as 144 x 256, a quicker compile


def check_reset_and_step(world, obs: str, drones: int = 2):
    env = E.CorridorEnv(world, E.EnvConfig(obs=obs, camera=SMALL))
    forward = jnp.tile(jnp.array([0.0, 1.0, 0.0]), (drones, 1))
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    states = [reset(jax.random.split(jax.random.PRNGKey(0), drones))]
    for _ in range(2):
        states.append(step(states[-1], forward))  # compiled once
    for s in states:
        declared = env.observation_size
        assert set(s.obs) == set(declared)
        for k, shape in declared.items():
            assert s.obs[k].shape == (drones,) + tuple(shape), (k, s.obs[k].shape)
        assert s.obs["state"].dtype == jnp.float32
        if obs == "multimodal":
            assert s.obs["image"].dtype == jnp.uint8
        assert s.reward.shape == s.done.shape == (drones,)
        for leaf in jax.tree.leaves((s.obs, s.reward, s.done, s.metrics)):
            assert np.isfinite(np.asarray(leaf, np.float64)).all()
