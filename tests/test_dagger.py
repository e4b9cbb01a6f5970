"""DAgger (training/dagger.py): the BC loss, the schedule, which drones plan when, the
expert's stored labels at the true state and their checkpoint, the default run untouched,
and pure imitation learning the expert's actions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State

from jaxuav import fields as F
from jaxuav.agents import sac as S
from jaxuav.envs import expert as E
from jaxuav.sim import flight
from jaxuav.training import checkpoint as ckpt
from jaxuav.training import config as C
from jaxuav.training import dagger as D
from jaxuav.training import program as T

from probe_envs import SHORT_SCENE, Lasting, OneStep, probe_config
from test_sac import WINDOW, fake_nets


def test_bc_loss_and_the_schedule_by_hand():
    # v_max 2: means atanh(0.5) and 0 give the actions 1 and 0.
    mean = jnp.array([[np.arctanh(0.5), 0.0], [0.0, 0.0], [5.0, 5.0]], jnp.float32)
    expert = jnp.array([[2.0, 0.0], [0.5, -1.0], [0.0, 0.0]], jnp.float32)
    valid = jnp.array([True, True, False])
    # (1 - 2)^2 + 0 = 1 and 0.25 + 1 = 1.25 over the two valid positions.
    assert float(S.bc_loss(mean, expert, valid, 2.0)) == pytest.approx(1.125, rel=1e-6)
    # With SAC's loss: eq. 14 of the fake nets (test_sac's by-hand value) + w x BC.
    window = {**WINDOW, "expert_action": jnp.array([[0.0, 0.0], [0.3, 0.1], [9.0, 9.0]])}
    critic = {"w": jnp.array([1.0, 3.0])}
    sac, logp = S.actor_loss(fake_nets(), 1.0, {"scale": 1.0}, critic, jnp.log(0.5), window, None)
    bc_by_hand = np.mean([np.sum((np.tanh([0.1, 0.2]) - [0.0, 0.0]) ** 2),
                          np.sum((np.tanh([0.3, -0.1]) - [0.3, 0.1]) ** 2)])
    fake = fake_nets()
    loss, (logp2, bc) = S.dagger_actor_loss(fake, 1.0, {"scale": 1.0}, critic, jnp.log(0.5), window, None, 4.0)
    assert float(bc) == pytest.approx(bc_by_hand, rel=1e-6)
    assert float(loss) == pytest.approx(float(sac) + 4.0 * bc_by_hand, rel=1e-6) and float(logp2) == float(logp)
    # Pure imitation: the BC term alone, no critic read.
    alone, _ = S.dagger_actor_loss(fake, 1.0, {"scale": 1.0}, None, jnp.log(0.5), window, None, 4.0, rl=False)
    assert float(alone) == pytest.approx(4.0 * bc_by_hand, rel=1e-6)
    # Linear from (weight, beta) to (final_weight, 0) over decay_steps, then held; constant without.
    cfg = D.DaggerConfig(weight=2.0, final_weight=0.5, decay_steps=100, beta=0.8)
    for steps, want in ((0, (2.0, 0.8)), (25, (1.625, 0.6)), (100, (0.5, 0.0)), (400, (0.5, 0.0))):
        np.testing.assert_allclose(D.schedule(cfg, jnp.int32(steps)), want, rtol=1e-6)
    np.testing.assert_allclose(D.schedule(D.DaggerConfig(weight=2.0, beta=0.3), jnp.int32(9)), (2.0, 0.3), rtol=1e-6)


def test_config_is_checked_and_an_env_without_an_expert_refused():
    with pytest.raises(F.ConfigError, match=r"dagger.beta = 1.5: expected a probability in \[0, 1\]"):
        C.preset("cpu", dagger=dict(beta=1.5))
    with pytest.raises(F.ConfigError, match="dagger.weight = -1.0: expected >= 0"):
        C.override(C.preset("cpu"), ["dagger.weight=-1"])
    with pytest.raises(F.ConfigError, match="dagger.rl = false with net.actor_reads_critic_cnn = true"):
        C.preset("gpu_images", net=dict(actor_reads_critic_cnn=True), dagger=dict(weight=1.0, rl=False))
    with pytest.raises(ValueError, match="dagger.weight > 0: Lasting has no expert"):
        T.make_train(probe_config(dict(net=dict(arch="mlp")), dagger=dict(weight=1.0)), env=Lasting())


def test_each_group_of_drones_plans_its_first_drone_without_a_plan():
    """Groups of 2 over 5 drones ([0, 1], [2, 3], [4]): a step plans the first drone of each
    group that lacks a plan, a drone that starts an episode plans again, and the others keep
    theirs. The plan here is 10 x the drone's observation, its action plan + observation."""
    teach = D.Teacher(plan_one=lambda s: 10.0 * s.obs, act_one=lambda p, s: (p + s.obs)[None], group=2)

    def states(obs, first):
        obs = jnp.asarray(obs, jnp.float32)
        return State(pipeline_state=None, obs=obs, reward=jnp.zeros(5), done=jnp.zeros(5), metrics={},
                     info={"first": jnp.asarray(first, jnp.float32)})

    plans = teach.init(states(np.arange(5), np.ones(5)))
    steps = (([0, 1, 2, 3, 4], [1, 1, 1, 1, 1], [1, 0, 1, 0, 1]),
             ([0, 1, 2, 3, 4], [0, 0, 0, 0, 0], [1, 1, 1, 1, 1]),
             ([0, 1, 7, 3, 4], [0, 0, 1, 0, 0], [1, 1, 1, 1, 1]))  # drone 2 starts an episode at 7
    plan_by_hand = ([0, 0, 20, 0, 40], [0, 10, 20, 30, 40], [0, 10, 70, 30, 40])
    for (obs, first, known_by_hand), want in zip(steps, plan_by_hand):
        plans, action, known = teach.label(plans, states(obs, first))
        np.testing.assert_array_equal(known, np.asarray(known_by_hand, bool))
        np.testing.assert_array_equal(plans.plan, want)
        np.testing.assert_array_equal(action[:, 0], np.asarray(want) + np.asarray(obs))


def _probe(**kw):
    base = dict(num_drones=8, total_steps=8 * 40 * 4, random_steps=8 * 10, replay_size=8 * 64,
                iters_per_chunk=40, eval_every=2, eval_episodes=8, env=dict(max_steps=2),
                net=dict(arch="mlp", mlp_hidden=32), sac=dict(batch_size=32, window=2, grad_updates_per_step=1,
                                                               n_step=1))
    return probe_config(base, **kw)


def test_off_by_default_the_program_and_replay_are_unchanged():
    """`dagger.weight` = 0 is off whatever the other fields say: the same jitted program (its
    lowered text) and the same replay layout as the default, no label, no BC metric."""
    default = T.make_train(_probe(), env=OneStep())
    inert = T.make_train(_probe(dagger=dict(beta=0.7, rl=False, decay_steps=50, final_weight=1.0)), env=OneStep())
    ts = default.init(jax.random.PRNGKey(0))
    assert "expert_action" not in ts.replay.data and ts.teacher is None
    assert default.run_chunk.lower(ts).as_text() == inert.run_chunk.lower(ts).as_text()
    on = T.make_train(_probe(dagger=dict(weight=1.0)), env=OneStep())
    assert on.run_chunk.lower(on.init(jax.random.PRNGKey(0))).as_text() != default.run_chunk.lower(ts).as_text()


def test_the_replay_stores_the_experts_action_at_the_true_state_and_a_checkpoint_keeps_it(tmp_path):
    """One step of two drones in a corridor with state noise, one plan a step: the first
    drone's record holds the expert's command for its layout at its true position (not the
    noisy one it observes) as a known label, and with beta = 1 it flies it; the second waits
    for its plan (label unknown) and flies the student's action. The next step plans the
    second drone, and a checkpoint restores the plans and labels as they were."""
    scene = tmp_path / "short.toml"
    scene.write_text(SHORT_SCENE)
    cfg = C.preset("cpu", scene=str(scene), num_drones=2, total_steps=4, random_steps=0, replay_size=2 * 20,
                   iters_per_chunk=1, demos=0, env=dict(max_steps=40, integrator="Euler", sensors=dict(pos_noise=0.5)),
                   net=dict(mlp_hidden=8), sac=dict(batch_size=4, grad_updates_per_step=0, n_step=1),
                   dagger=dict(weight=1.0, beta=1.0, plans_per_step=1))
    tr = T.make_train(cfg)
    ts = tr.init(jax.random.PRNGKey(0))
    s = jax.device_get(ts.env)  # run_chunk donates ts
    env = tr.eval_env
    ts, _ = tr.run_chunk(ts)
    data = jax.device_get(ts.replay.data)
    plan = E.plan(env.world, jax.tree.map(lambda x: x[0], s.info["layout"]))
    want = np.asarray(E.act(plan, flight.position(jax.tree.map(lambda x: x[0], s.pipeline_state)), env.v_max))
    np.testing.assert_allclose(data["expert_action"][0, 0], want, rtol=1e-5, atol=1e-6)
    offset, scale = env.state_scaling()
    seen = s.obs["state"][0, :3] * scale[:3] + offset[:3]  # the position the drone observes
    assert np.max(np.abs(np.asarray(E.act(plan, jnp.asarray(seen, jnp.float32), env.v_max)) - want)) > 0.05
    np.testing.assert_array_equal(data["expert_valid"][0], [True, False])
    np.testing.assert_array_equal(data["action"][0, 0], data["expert_action"][0, 0])
    assert not np.allclose(data["action"][0, 1], data["expert_action"][0, 1])  # the student's
    np.testing.assert_array_equal(np.asarray(ts.teacher.ready), [True, False])
    ts, _ = tr.run_chunk(ts)
    np.testing.assert_array_equal(np.asarray(ts.teacher.ready), [True, True])
    np.testing.assert_array_equal(np.asarray(ts.replay.data["expert_valid"][1]), [True, True])
    saver = ckpt.Checkpointer(tmp_path / "run")
    saver.save(4, ckpt.state_tree(ts, True), {})
    saver.close()
    tree, _ = ckpt.restore(tmp_path / "run", ckpt.abstract_target(cfg, ts), "last")
    for got, had in ((tree["teacher"], ts.teacher), (tree["replay"].data, ts.replay.data)):
        assert all(jax.tree.leaves(jax.tree.map(np.array_equal, got, jax.device_get(had))))


@pytest.mark.slow
def test_pure_imitation_learns_the_experts_actions():
    """Pure imitation (rl false) on the OneStep probe, whose expert plays the best action
    0.5 c: the BC loss of the deterministic policy falls more than 10x within 440 updates
    (beta falling from 0.5 to 0 over the first chunk), no critic is trained, and the policy
    earns the probe's best return."""
    cfg = _probe(total_steps=8 * 40 * 3, sac=dict(grad_updates_per_step=4, learning_rate=3e-3),
                 dagger=dict(weight=1.0, final_weight=1.0, rl=False, beta=0.5, decay_steps=8 * 40))
    tr = T.make_train(cfg, env=OneStep())

    def bc_of(actor):  # the mean over both contexts of the squared error to 0.5 c
        errs = []
        for c in (1.0, -1.0):
            (mean, _), _ = tr.nets.actor_step(actor, {"state": jnp.array([c, 1.0])}, True, tr.nets.actor_init_memory())
            errs.append(float(jnp.sum((tr.nets.deterministic_action(mean, tr.v_max) - 0.5 * c) ** 2)))
        return np.mean(errs)

    ts = tr.init(jax.random.PRNGKey(0))
    before, critic = bc_of(ts.sac.actor), jax.device_get(ts.sac.critic)  # run_chunk donates ts
    for _ in range(3):
        ts, m = tr.run_chunk(ts)
        assert float(m["train/critic_loss"]) == 0.0 and float(m["train/dagger_weight"]) == 1.0
    assert bc_of(ts.sac.actor) < before / 10 and float(m["train/bc_loss"]) < before / 10, (before, bc_of(ts.sac.actor))
    assert all(jax.tree.leaves(jax.tree.map(np.array_equal, ts.sac.critic, critic)))
    e = jax.device_get(tr.evaluate(ts.sac.actor, jax.random.PRNGKey(3)))
    assert float(e["eval/return"]) > 0.99
