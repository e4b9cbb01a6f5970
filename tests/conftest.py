"""XLA's CPU compile flags for the suite, and the test order for pytest-xdist: the slowest
files first.

The suite is bound by XLA's compiles on the CPU, most of which is LLVM optimising code that
the tests then run for a few steps. At `--xla_backend_optimization_level=0` the slow tests
that train (tests/test_sac.py's learning tests) took 110 s where they took 184 s at the
default, on the 2-core CPU: their programs compile in about half the time and their runs
are short. A test that runs a long program runs longer at level 0: the encoder's tiny
training (121 s at level 0, 31 s at the default) runs in a process of its own at the default
level (tests/test_encoder.py). The expert's whole flights stay: their 4,000 substeps take
about 20 s at any level, bound by the cost of each small op, not by its code.

`--xla_cpu_use_fusion_emitters=false` emits the fused loops by XLA's older elemental emitter,
which compiles them in about half the time: the expert's env1 flight compiled in 2.7-3.6 s
against 6.2-6.7 s (whole test 21 s against 27 s), and the whole suite took 876 s against
1,274 s on the 2-core CI (jax 0.10.2). The suite's numerical checks (parity with MuJoCo C,
numbers recorded by an earlier version) pass with either flag at either value; XLA_FLAGS that
names a flag keeps its own value. The costs below are these flags'.

pyproject runs `-n 2 --dist loadfile`: each file goes whole to one of two workers, handed out
in collection order as workers free up. Collected alphabetically, test_train.py (about 5
minutes on the 2-core CI) came last, so a run could end with one worker busy on it and the
other idle. Longest first, the last files handed out are the short ones. The costs are
worker seconds of each file on the 2-core CPU (from `pytest --durations`); a file not listed
keeps its place after them.
"""

import os

for flag, value in (("--xla_backend_optimization_level", "0"), ("--xla_cpu_use_fusion_emitters", "false")):
    if flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" {flag}={value}").strip()

FILE_SECONDS = {
    "test_eval.py": 200,
    "test_train.py": 185,
    "test_expert.py": 155,
    "test_sac.py": 135,
    "test_env.py": 130,
    "test_networks.py": 120,
    "test_seeds.py": 115,
    "test_curriculum.py": 105,
    "test_encoder.py": 90,
    "test_config.py": 85,
    "test_ppo.py": 80,
    "test_sharding.py": 75,
    "test_scene.py": 55,
    "test_smoke.py": 50,
    "test_robust.py": 50,
    "test_flight.py": 45,
    "test_dagger.py": 30,
    "test_gtrxl.py": 30,
    "test_brax.py": 25,
    "test_suite.py": 20,
    "test_episodes.py": 20,
    "test_experiments.py": 15,
    "test_camera.py": 15,
    "test_replay.py": 12,
    "test_pool.py": 10,
    "test_plots.py": 7,
    "test_packaging.py": 1,
}


def pytest_collection_modifyitems(session, config, items):
    # sorted() is stable: tests keep their order within a file.
    items[:] = sorted(items, key=lambda item: -FILE_SECONDS.get(item.path.name, 0))
