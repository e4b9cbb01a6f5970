"""A persistent XLA compilation cache for the command-line tools.

The training step of a GTrXL-SAC agent takes tens of seconds to compile on a laptop CPU and
about a minute on a GPU; the cache makes every later `python train.py` / `python eval.py`
with the same shapes start in seconds. An explicit `JAX_COMPILATION_CACHE_DIR` (as CI sets)
wins; `JAXUAV_COMPILE_CACHE=off` disables it.
"""

from __future__ import annotations

import os
import pathlib

import jax


def default_dir() -> pathlib.Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "jaxuav" / "xla"


def enable() -> str | None:
    """Point jax at the cache directory; returns it, or None when disabled or unwritable."""
    if os.environ.get("JAXUAV_COMPILE_CACHE", "").lower() in ("0", "off", "false", "no"):
        return None
    path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(default_dir())
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None  # a read-only home: run uncached rather than fail
    jax.config.update("jax_compilation_cache_dir", path)
    # Only programs that took a while to compile are worth the disk.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path
