"""Environments by name."""

import pytest

from jaxuav import envs
from jaxuav.envs import corridor as E
from jaxuav.fields import ConfigError
from jaxuav.sim import camera as cam

from probe_envs import SHORT_SCENE


@pytest.fixture(scope="module")
def short_scene(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "short.toml"
    path.write_text(SHORT_SCENE)
    return str(path)


def test_registry_names_the_shipped_scenes_and_refuses_others(short_scene):
    assert envs.registered() == ("env1", "env2", "env3", "random")
    env = envs.make("env1", obs="multimodal", camera={"height": 8, "width": 16})
    assert isinstance(env, E.CorridorEnv) and env.world.scene.name == "env1"
    assert env.config == E.EnvConfig(obs="multimodal", camera=cam.Camera(height=8, width=16))
    assert env.observation_size == {"state": (10,), "image": (8, 16)}
    assert envs.make("env3", camera=cam.Camera(height=4)).config.camera.height == 4
    assert envs.make(short_scene).world.corridor.goal_y == 7.0
    with pytest.raises(ValueError, match=r"^unknown environment 'env9': expected one of env1, env2, env3, random or"):
        envs.make("env9")
    with pytest.raises(ConfigError, match=r"unknown field 'ob' \(did you mean obs\?\)"):
        envs.make("env1", ob="multimodal")
    with pytest.raises(ConfigError, match="unit_actions = 1: expected true or false"):
        envs.make("env1", unit_actions=1)
