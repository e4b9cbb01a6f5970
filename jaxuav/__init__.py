"""jaxuav: GTrXL-SAC quadrotor corridor flight, end to end in JAX and MJX."""

__version__ = "0.1.0"
