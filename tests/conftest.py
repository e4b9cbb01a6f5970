"""XLA's optimisation level for the suite, and the test order for pytest-xdist: the slowest
files first.

The suite is bound by XLA's compiles on the CPU, most of which is LLVM optimising code that
the tests then run for a few steps. At `--xla_backend_optimization_level=0` the slow tests
that train (tests/test_sac.py's learning tests) took 110 s where they took 184 s at the
default, on the 2-core CPU: their programs compile in about half the time and their runs
are short. A test that runs a long program runs longer at level 0: the encoder's tiny
training (121 s at level 0, 31 s at the default) runs in a process of its own at the default
level (tests/test_encoder.py); the expert's whole flights stay, their time mostly compiling.
The costs below are level 0's. The suite's numerical checks (parity with MuJoCo C, numbers
recorded by an earlier version) pass at either level; set XLA_FLAGS with that flag to choose
another.

pyproject runs `-n 2 --dist loadfile`: each file goes whole to one of two workers, handed out
in collection order as workers free up. Collected alphabetically, test_train.py (about 5
minutes on the 2-core CI) came last, so a run could end with one worker busy on it and the
other idle. Longest first, the last files handed out are the short ones. The costs are
worker seconds of each file on the 2-core CPU (from `pytest --durations`); a file not listed
keeps its place after them.
"""

import os

if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

FILE_SECONDS = {
    "test_eval.py": 340,
    "test_env.py": 310,
    "test_encoder.py": 220,
    "test_train.py": 260,
    "test_seeds.py": 170,
    "test_expert.py": 220,
    "test_sac.py": 220,
    "test_networks.py": 220,
    "test_smoke.py": 60,
    "test_config.py": 130,
    "test_flight.py": 130,
    "test_sharding.py": 110,
    "test_robust.py": 90,
    "test_scene.py": 100,
    "test_ppo.py": 105,
    "test_dagger.py": 50,
    "test_episodes.py": 30,
    "test_pool.py": 40,
    "test_brax.py": 40,
    "test_suite.py": 25,
    "test_gtrxl.py": 30,
    "test_camera.py": 25,
    "test_packaging.py": 5,
}


def pytest_collection_modifyitems(session, config, items):
    # sorted() is stable: tests keep their order within a file.
    items[:] = sorted(items, key=lambda item: -FILE_SECONDS.get(item.path.name, 0))
