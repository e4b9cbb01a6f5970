"""`python -m jaxuav.encoder`: the command in `cli.py`."""

import sys

from jaxuav.encoder.cli import main

if __name__ == "__main__":
    sys.exit(main())
