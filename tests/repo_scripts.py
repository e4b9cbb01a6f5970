"""The repository's scripts (train.py, eval.py) as modules, for tests that call their
functions or their `main` in this process."""

import importlib.util
import pathlib

ROOT = pathlib.Path(__file__).resolve().parent.parent


def script(name: str):
    """`<name>.py` from the repository's root, executed afresh as the module `<name>_cli`."""
    spec = importlib.util.spec_from_file_location(f"{name}_cli", ROOT / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
