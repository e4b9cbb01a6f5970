"""`python -m jaxuav.sim.scene`: the command in `cli.py`."""

import sys

from jaxuav.sim.scene.cli import main

if __name__ == "__main__":
    sys.exit(main())
