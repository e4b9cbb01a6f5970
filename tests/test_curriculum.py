"""The obstacle-count curriculum (training/curriculum.py): the capped pool draw, the level's
rule by hand, the refusals, a training program whose level rises chunk by chunk, its resets
(AutoReset's) drawn under it, while its evaluation flies the whole family, and a resume that
goes on from the level its checkpoint kept."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxuav import fields as F
from jaxuav.envs import corridor as E
from jaxuav.sim import scene
from jaxuav.training import config as C
from jaxuav.training import curriculum as CU
from jaxuav.training import program as T

from probe_envs import EMPTY_CORRIDOR
from test_pool import OBSTACLES, POOL

POOL_SCENE = EMPTY_CORRIDOR + POOL + OBSTACLES  # a pool of five, count [1, 4]


@pytest.fixture(scope="module")
def pool_world():
    return scene.compile(scene.loads(POOL_SCENE, "pool.toml"))


def test_the_capped_draw_stays_under_the_cap_and_the_uncapped_one_is_unchanged(pool_world):
    keys = jax.random.split(jax.random.PRNGKey(4), 2000)
    draw = jax.jit(jax.vmap(pool_world.sample_layout, in_axes=(0, None)))
    free = jax.jit(jax.vmap(pool_world.sample_layout))(keys)
    for most, counts in ((None, (1, 2, 3, 4)), (4, (1, 2, 3, 4)), (2, (1, 2)), (1, (1,)), (0, (1,)), (9, (1, 2, 3, 4))):
        got = free if most is None else draw(keys, jnp.int32(most))
        n = np.asarray(got.obstacle_present).sum(-1)
        assert sorted(set(n.tolist())) == list(counts), most  # every count of [lo, min(hi, most)], no other
        if most is not None and most >= 4:
            # At or past the pool's top the cap changes nothing: the same layouts as no cap.
            for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(free)):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_level_rises_by_one_on_success_and_never_past_the_pool():
    cfg = CU.CurriculumConfig(on=True, promote_at=0.75, min_episodes=10)
    state = E.State(pipeline_state=None, obs={}, reward=jnp.zeros(3), done=jnp.zeros(3), metrics={},
                    info={"most_obstacles": jnp.full(3, 2, jnp.int32), "first": jnp.zeros(3)})
    # (episodes judged, of them successes) -> the next level
    cases = [((10, 7.5), 3), ((40, 36), 3), ((40, 29.6), 2), ((9, 9), 2), ((0, 0), 2)]
    for (counted, succeeded), want in cases:
        got, m = CU.advance(cfg, state, {"judged": jnp.float32(counted), "judged_success": jnp.float32(succeeded)},
                            (1, 4))
        np.testing.assert_array_equal(np.asarray(got.info["most_obstacles"]), [want] * 3)
        assert {k: float(v) for k, v in m.items()} == {
            "curriculum/most_obstacles": want, "curriculum/judged": counted,
            "curriculum/judged_success": pytest.approx(succeeded / max(counted, 1))}
        assert "first" in got.info
    top = state.replace(info={**state.info, "most_obstacles": jnp.full(3, 4, jnp.int32)})
    got, _ = CU.advance(cfg, top, {"judged": jnp.float32(100), "judged_success": jnp.float32(100)}, (1, 4))
    assert np.all(np.asarray(got.info["most_obstacles"]) == 4)


def test_only_episodes_drawn_under_the_level_are_judged():
    """Four drones' last step: three ended, of which one was drawn under an earlier level."""
    state = E.State(pipeline_state=None, obs={}, reward=jnp.zeros(4), done=jnp.array([1.0, 1.0, 1.0, 0.0]),
                    metrics={"episode/success": jnp.array([1.0, 1.0, 0.0, 1.0])},
                    info={"most_obstacles": jnp.full(4, 3, jnp.int32), "drawn_under": jnp.array([2, 3, 3, 3])})
    got = CU.judged(state, state.done > 0)
    counted, succeeded = got["judged"], got["judged_success"]
    np.testing.assert_array_equal(np.asarray(counted), [0.0, 1.0, 1.0, 0.0])
    np.testing.assert_array_equal(np.asarray(succeeded), [0.0, 1.0, 0.0, 0.0])


def test_a_chunk_that_judged_nothing_gives_no_success_rate_to_tensorboard():
    from jaxuav.training import logs

    row = {"chunk/episodes": 4.0, "curriculum/most_obstacles": 3.0, "curriculum/judged": 0.0,
           "curriculum/judged_success": 0.0}
    assert sorted(logs.scalars(row)) == ["chunk/episodes", "curriculum/judged", "curriculum/most_obstacles"]
    judged = {**row, "curriculum/judged": 5.0}
    assert logs.scalars(judged)["curriculum/judged_success"] == 0.0  # judged, none succeeded: a real 0


def test_the_curriculum_needs_a_pool_and_sane_rates(pool_world):
    on = CU.CurriculumConfig(on=True)
    assert CU.levels(CU.CurriculumConfig(), None) is None
    assert CU.levels(on, E.CorridorEnv(pool_world)) == (1, 4)
    with pytest.raises(F.ConfigError, match=r"curriculum.on = true: scene 'env1' draws no pool \(\[pool\] table\)"):
        T.make_train(C.override(C.preset("cpu"), ["curriculum.on=true"]))
    with pytest.raises(ValueError, match="curriculum.promote_at = 1.5: expected a rate in"):
        C.override(C.preset("cpu"), ["curriculum.promote_at=1.5"])
    with pytest.raises(ValueError, match="curriculum.min_episodes = 0: expected >= 1"):
        C.override(C.preset("cpu"), ["curriculum.min_episodes=0"])


def _pool_scene(tmp_path):
    """POOL_SCENE as a file, for the configs that name their scene by path."""
    path = tmp_path / "pool.toml"
    path.write_text(POOL_SCENE)
    return path


def _every_chunk_promotes(tmp_path, *sets):
    """The cpu preset on POOL_SCENE with 3-step episodes, 6-iteration chunks of 8 drones, no
    learning, and promote_at 0: every chunk that judges an episode promotes."""
    return C.override(C.preset("cpu"), [f"scene={_pool_scene(tmp_path)}", "num_drones=8", "iters_per_chunk=6",
                                        "random_steps=48", "env.max_steps=3", "env.spread_starts=0", "demos=0",
                                        "curriculum.on=true", "curriculum.promote_at=0", "curriculum.min_episodes=1",
                                        "sac.batch_size=8", "replay_size=512", "sac.grad_updates_per_step=0", *sets])


# The ROW_KEYS of `_every_chunk_promotes`' first four chunks
# (test_a_training_program_raises_its_level_chunk_by_chunk derives them).
ROW_KEYS = ("chunk/episodes", "curriculum/judged", "curriculum/most_obstacles")
ROWS = [(8, 8, 2), (16, 8, 3), (8, 0, 3), (16, 16, 4)]


@pytest.mark.slow
def test_a_training_program_raises_its_level_chunk_by_chunk(tmp_path, pool_world):
    """promote_at 0: a chunk that ends an episode drawn under its level adds an obstacle.

    With max_steps 3 every drone's episodes run on a period of 4 iterations: reset at
    iteration 4k (the first by `init`), end at 4k + 3. A chunk is 6 iterations, c's the
    iterations 6c + 1 to 6c + 6, and its resets draw under its level L_c:
      chunk 0 (L 1): ends at 3, drawn at 0 under 1: 8 judged -> 2
      chunk 1 (L 2): ends at 7 (drawn at 4 under 1) and 11 (at 8 under 2): 8 of 16 -> 3
      chunk 2 (L 3): ends at 15, drawn at 12 under 2: none judged -> 3
      chunk 3 (L 3): ends at 19 and 23, drawn at 16 and 20 under 3: 16 -> 4
    Evaluation flies the whole family (its env has no cap)."""
    tr = T.make_train(_every_chunk_promotes(tmp_path))
    assert "most_obstacles" not in jax.eval_shape(tr.eval_env.reset, jax.random.PRNGKey(0)).info
    ts = tr.init(jax.random.PRNGKey(0))
    counts = lambda s: np.asarray(s.env.info["layout"].obstacle_present).sum(-1)
    assert np.all(np.asarray(ts.env.info["most_obstacles"]) == 1) and np.all(counts(ts) == 1)
    rows = []
    for chunk in range(4):
        before = int(np.asarray(ts.env.info["most_obstacles"])[0])
        ts, m = tr.run_chunk(ts)
        assert float(m["episode/steps"]) == 3.0  # the counts below assume no episode ends early
        assert counts(ts).max() <= before  # AutoReset drew under the chunk's own level
        if chunk == 0:  # its resets drew at level 1: the cap reached the resets after the first
            assert np.all(counts(ts) == 1)
        rows.append(tuple(float(m[k]) for k in ROW_KEYS))
    assert rows == ROWS
    assert counts(ts).max() >= 2


@pytest.mark.slow
def test_a_resumed_run_goes_on_from_the_level_its_checkpoint_kept(tmp_path):
    """Cut after chunk 1's checkpoint (level 3), the resumed run judges and promotes as the
    program run straight through does (ROWS): the level and each drone's drawn_under come back
    with the env state."""
    from jaxuav.training import runner
    from test_train import Stop

    cfg = _every_chunk_promotes(tmp_path, "total_steps=192", "eval_every=2", "eval_episodes=2")

    rows = lambda got: [tuple(r[k] for k in ROW_KEYS) for r in got]

    def stop_after_checkpoint(row, n):
        if row["chunk"] == 1:
            raise Stop

    with pytest.raises(Stop):
        runner.fit(cfg, tmp_path / "cut", progress=stop_after_checkpoint)
    _, resumed = runner.fit(cfg, tmp_path / "cut", resume=True)
    assert [r["chunk"] for r in resumed] == [0, 1, 2, 3] and rows(resumed) == ROWS


def test_ppo_carries_and_reports_the_level_too(tmp_path):
    """PPO's program (traced, not compiled): the level in each drone's state and in the row."""
    tr = T.make_train(C.override(C.preset("cpu_ppo"), [f"scene={_pool_scene(tmp_path)}", "curriculum.on=true"]))
    ts = jax.eval_shape(tr.init, jax.random.PRNGKey(0))
    nxt, m = jax.eval_shape(tr.run_chunk, ts)
    assert ts.env.info["most_obstacles"].shape == (tr.config.num_drones,) == nxt.env.info["most_obstacles"].shape
    assert m["curriculum/most_obstacles"].shape == m["curriculum/judged"].shape == ()
    assert m["curriculum/judged_success"].shape == ()
