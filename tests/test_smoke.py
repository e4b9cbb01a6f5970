"""Every shipped scene: reset and step compile under jit and vmap, give the declared shapes
and dtypes, and nothing is NaN (`smoke.check_reset_and_step`). env1 is in the quick tier, in
every observation mode; each other scene costs about half a minute of compiling on a CPU, so
those run with the whole suite (`slow`), multimodal only: the sensor observation does not
depend on the scene, and tests/test_expert.py compiles and flies every scene's sensor step."""

import pytest

from jaxuav.envs.corridor import OBS_MODES
from jaxuav.sim import scene as sc
from smoke import SCENES, check_reset_and_step


def test_every_scene_is_shipped():
    assert {"env1", "env2", "env3", "random"} <= set(SCENES)


@pytest.mark.parametrize("name", [n if n == "env1" else pytest.param(n, marks=pytest.mark.slow) for n in SCENES])
def test_reset_and_step_compile_with_the_declared_shapes(name):
    world = sc.load_world(sc.scene_path(name))  # compiled once for both modes
    for obs in OBS_MODES if name == "env1" else ("multimodal",):
        check_reset_and_step(world, obs)
