"""jaxuav: GTrXL-SAC quadrotor corridor flight, end to end in JAX and MJX."""

# MJX is imported here, first, so that its notice about the optional warp backend is muted
# (`_mjx`) whichever module imports it next: brax imports `mujoco.mjx` itself.
from jaxuav.sim import _mjx

del _mjx  # the import is the point, not the name

__version__ = "0.1.0"
