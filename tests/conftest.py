"""Test order for pytest-xdist: the slowest files first.

pyproject runs `-n 2 --dist loadfile`: each file goes whole to one of two workers, handed out
in collection order as workers free up. Collected alphabetically, test_train.py (about 5
minutes on the 2-core CI) came last, so a run could end with one worker busy on it and the
other idle. Longest first, the last files handed out are the short ones. The costs are
worker seconds on the 2-core CPU (`pytest --durations=0`, 2026-12-17); a file not listed
keeps its place after them.
"""

FILE_SECONDS = {
    "test_env.py": 310,
    "test_train.py": 310,
    "test_eval.py": 255,
    "test_expert.py": 240,
    "test_sac.py": 205,
    "test_networks.py": 180,
    "test_flight.py": 105,
    "test_scene.py": 100,
    "test_gtrxl.py": 60,
    "test_camera.py": 50,
}


def pytest_collection_modifyitems(session, config, items):
    # sorted() is stable: tests keep their order within a file.
    items[:] = sorted(items, key=lambda item: -FILE_SECONDS.get(item.path.name, 0))
