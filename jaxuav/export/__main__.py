"""`python -m jaxuav.export`: the command in `cli.py`."""

import sys

from jaxuav.export.cli import main

if __name__ == "__main__":
    sys.exit(main())
