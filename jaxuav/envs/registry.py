"""Environments by name: the shipped scenes, or any scene file, under an `EnvConfig`.

    env = make("env1", obs="multimodal")                # scenes/env1.toml, the camera on
    env = make("path/to/mine.toml", unit_actions=True)   # any scene file
    registered()                                          # ('env1', 'env2', 'env3', 'random')

The names are the files of the repository's scenes/ directory, found as `train.py --scene`
and the config's `scene` find them (`sim.scene.scene_path`, `SCENES_DIR`). Keyword arguments
are `EnvConfig` fields, checked as a config file's are (an unknown field is refused with the
nearest names; a section such as `camera` is given as a dict of its fields, or whole).
"""

from __future__ import annotations

import dataclasses
import pathlib

from jaxuav import fields as F
from jaxuav.envs.corridor import CorridorEnv, EnvConfig
from jaxuav.sim import scene as sc


def registered() -> tuple[str, ...]:
    """The names `make` knows: the shipped scenes, sorted."""
    return tuple(sorted(p.stem for p in sc.SCENES_DIR.glob("*.toml")))


def make(name, *, flight=None, encoder=None, **config) -> CorridorEnv:
    """The CorridorEnv of a shipped scene (`registered()`) or of a scene file's path, under
    the default `EnvConfig` changed by `config`; `flight` and `encoder` as `CorridorEnv`
    takes them. Raises ValueError in one line: an unknown name (with the known ones), a bad
    field (ConfigError), a bad scene file (SceneError, naming the file)."""
    path = sc.scene_path(name)
    bare = pathlib.Path(str(name)).suffix != ".toml" and len(pathlib.Path(str(name)).parts) == 1
    if bare and not path.exists():
        raise ValueError(f"unknown environment {str(name)!r}: expected one of {', '.join(registered())} "
                         "or a path to a scene .toml file")
    values = {k: F.to_dict(v) if dataclasses.is_dataclass(v) else v for k, v in config.items()}
    cfg = F.build(EnvConfig, values)
    return CorridorEnv(path, cfg, flight=flight, encoder=encoder)
