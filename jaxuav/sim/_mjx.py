"""`mujoco.mjx`, imported without its notice that the optional warp backend is missing.

MJX prints "Failed to import warp: ..." on stdout at import when NVIDIA warp is not installed.
jaxuav uses MJX's JAX backend only, so to a user the line reads as an error that is not one.
The package imports it first (`jaxuav/__init__.py`) and every jaxuav module takes `mjx` from
here; other lines the import prints still reach stdout.
"""

import contextlib
import io

_NOTICES = ("Failed to import warp:", "Failed to import mujoco_warp:")

_printed = io.StringIO()
with contextlib.redirect_stdout(_printed):
    from mujoco import mjx  # noqa: E402
for _line in _printed.getvalue().splitlines():
    if not _line.startswith(_NOTICES):
        print(_line)

__all__ = ["mjx"]
