"""jaxuav: GTrXL-SAC quadrotor corridor flight, end to end in JAX and MJX.

    policy = jaxuav.load_policy("runs/env1-gtrxl-sensor-s0")   # evaluation.restore.load_policy
    memory, action = jax.jit(policy.step)(policy.init, obs)     # one decision, action in m/s
"""

# MJX is imported here, first, so that its notice about the optional warp backend is muted
# (`_mjx`) whichever module imports it next: brax imports `mujoco.mjx` itself.
from jaxuav.sim import _mjx

del _mjx  # the import is the point, not the name

__version__ = "0.1.0"


def __getattr__(name):
    # `load_policy` is imported on first use, so that `import jaxuav` stays cheap and the
    # package root imports nothing of the layers above it until asked.
    if name == "load_policy":
        from jaxuav.evaluation.restore import load_policy  # on first use (see above)

        return load_policy
    raise AttributeError(f"module 'jaxuav' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), "load_policy"])
