"""Test order for pytest-xdist: the slowest files first.

pyproject runs `-n 2 --dist loadfile`: each file goes whole to one of two workers, handed out
in collection order as workers free up. Collected alphabetically, test_train.py (about 5
minutes on the 2-core CI) came last, so a run could end with one worker busy on it and the
other idle. Longest first, the last files handed out are the short ones. The costs are
worker seconds on the 2-core CPU (`pytest --durations=0`, 2026-12-21); a file not listed
keeps its place after them.
"""

FILE_SECONDS = {
    "test_eval.py": 290,
    "test_train.py": 305,
    "test_networks.py": 280,
    "test_env.py": 270,
    "test_sac.py": 255,
    "test_expert.py": 200,
    "test_scene.py": 90,
    "test_flight.py": 70,
    "test_gtrxl.py": 55,
    "test_camera.py": 35,
}


def pytest_collection_modifyitems(session, config, items):
    # sorted() is stable: tests keep their order within a file.
    items[:] = sorted(items, key=lambda item: -FILE_SECONDS.get(item.path.name, 0))
