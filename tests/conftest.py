"""XLA's optimisation level for the suite, and the test order for pytest-xdist: the slowest
files first.

The suite is bound by XLA's compiles on the CPU, most of which is LLVM optimising code that
the tests then run for a few steps. At `--xla_backend_optimization_level=0` the slow tests
that train (tests/test_sac.py's learning tests) took 110 s where they took 184 s at the
default, on the 2-core CPU: their programs compile in about half the time and the runs are
too short for the slower code to matter. The suite's numerical checks (parity with MuJoCo C,
numbers recorded by an earlier version) pass at either level; set XLA_FLAGS with that flag
to choose another.

pyproject runs `-n 2 --dist loadfile`: each file goes whole to one of two workers, handed out
in collection order as workers free up. Collected alphabetically, test_train.py (about 5
minutes on the 2-core CI) came last, so a run could end with one worker busy on it and the
other idle. Longest first, the last files handed out are the short ones. The costs are
worker seconds of the whole suite on the 2-core CPU (`pytest --durations=0`); a file not listed
keeps its place after them.
"""

import os

if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

FILE_SECONDS = {
    "test_eval.py": 330,
    "test_env.py": 270,
    "test_sac.py": 245,
    "test_networks.py": 240,
    "test_train.py": 215,
    "test_expert.py": 135,
    "test_config.py": 135,
    "test_smoke.py": 120,
    "test_scene.py": 75,
    "test_encoder.py": 65,
    "test_flight.py": 65,
    "test_gtrxl.py": 30,
    "test_camera.py": 25,
}


def pytest_collection_modifyitems(session, config, items):
    # sorted() is stable: tests keep their order within a file.
    items[:] = sorted(items, key=lambda item: -FILE_SECONDS.get(item.path.name, 0))
