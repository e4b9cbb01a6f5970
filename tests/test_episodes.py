"""The episode log (`training.episodes`, episodes.jsonl): order, wrap-around and capacity on
hand-built rows, every row of a tiny run against its hand-computed episode, a resume that
neither repeats nor loses a row, PPO's log; the convergence rule on curves of known answer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxuav.evaluation import plots
from jaxuav.training import config as C
from jaxuav.training import episodes as EL
from jaxuav.training import logs, runner
from jaxuav.training import program as T

from probe_envs import Ending, probe_config
from repo_scripts import script


def _step(log, ended, env_step, ret):
    """One env step of 3 drones: the episodes of `ended` end, each with its return."""
    ended = jnp.asarray(ended)
    cols = EL.columns({"episode/return": jnp.asarray(ret, jnp.float32)}, ended.astype(jnp.float32),
                      jnp.array([0.0, 1.0, 0.0]), jnp.int32(env_step), jnp.arange(3, dtype=jnp.int32))
    return EL.append(log, ended, cols)


def _keys(rows):
    return [(r["env_step"], r["drone"], r["return"]) for r in rows]


def test_the_log_keeps_completion_order_and_at_capacity_its_last_rows_and_their_count():
    log = EL.empty(4, {"episode/return", "reward/r1"})
    assert log.present() == ("env_step", "drone", "ret", "terminated", "truncated") and log.length is None
    log = _step(log, [False, True, True], 3, [9.0, 1.5, 2.5])
    rows, dropped = EL.host_rows(jax.device_get(log))
    # Drone 1 was truncated (its truncation flag), drone 2 terminated.
    assert rows == [{"env_step": 3, "drone": 1, "return": 1.5, "terminated": False, "truncated": True},
                    {"env_step": 3, "drone": 2, "return": 2.5, "terminated": True, "truncated": False}]
    assert dropped == 0 and int(log.count) == 2
    # Three more: five rows in a ring of four, the oldest overwritten, and counted.
    log = jax.jit(_step)(log, jnp.array([True, True, True]), 6, [0.1, 0.2, 0.3])
    rows, dropped = EL.host_rows(jax.device_get(log))
    assert _keys(rows) == [(3, 2, 2.5), (6, 0, 0.1), (6, 1, 0.2), (6, 2, 0.3)] and dropped == 1
    # The ring itself: the fifth row (slot 4 % 4 = 0) over the first, the second left in slot 1.
    assert int(log.count) == 5 and np.asarray(log.drone).tolist() == [2, 2, 0, 1]
    # One call of [2 steps, 3 drones], row-major (step, then drone), five rows into four: its last four kept.
    ended = jnp.array([[True, False, True], [True, True, True]])
    cols = EL.columns({"episode/return": jnp.arange(6, dtype=jnp.float32).reshape(2, 3)}, ended, jnp.zeros((2, 3)),
                      jnp.array([[3], [6]], jnp.int32), jnp.arange(3, dtype=jnp.int32))
    log = EL.append(EL.empty(4, {"episode/return"}), ended, cols)
    rows, dropped = EL.host_rows(jax.device_get(log))
    assert _keys(rows) == [(3, 2, 2.0), (6, 0, 3.0), (6, 1, 4.0), (6, 2, 5.0)] and dropped == 1
    assert EL.host_rows(jax.device_get(EL.empty(4, {})))[0] == []


def test_columns_come_from_the_env_metrics_it_reports_as_counts_and_flags():
    m = {"episode/return": jnp.array([52.25, -3.5]), "episode/steps": jnp.array([81.0, 7.0]),
         "episode/success": jnp.array([1.0, 0.0]), "episode/obstacles_passed": jnp.array([4.0, 1.0]),
         "episode/collision": jnp.array([0.0, 1.0]), "episode/non_finite": jnp.array([0.0, 0.0])}
    done = jnp.array([1.0, 1.0])
    log = EL.empty(2, m)
    log = EL.append(log, done > 0, EL.columns(m, done, jnp.zeros(2), jnp.int32(160), jnp.arange(2, dtype=jnp.int32)))
    rows, _ = EL.host_rows(jax.device_get(log))
    assert rows == [
        {"env_step": 160, "drone": 0, "return": 52.25, "length": 81, "terminated": True, "truncated": False,
         "success": True, "collision": False, "non_finite": False, "obstacles_passed": 4},
        {"env_step": 160, "drone": 1, "return": -3.5, "length": 7, "terminated": True, "truncated": False,
         "success": False, "collision": True, "non_finite": False, "obstacles_passed": 1}]
    assert [name for _, name in EL.COLUMNS] == list(rows[0])


def test_the_capacity_is_one_row_per_drone_and_env_step_of_a_chunk():
    assert C.derive(C.preset("gpu")).episode_capacity == 1024 * 50
    assert C.derive(C.preset("cpu_ppo")).episode_capacity == 64 * 64


def _check_rows(rows, n: int):
    """Rows of Ending(3) episodes on `n` drones, checked against each episode by hand: in order
    of completion, none missing or repeated, each row's values those of its length."""
    keys = [(r["env_step"], r["drone"]) for r in rows]
    assert keys == sorted(keys) and len(set(keys)) == len(keys)
    for r in rows:
        length = r["length"]
        assert r["return"] == length * (length + 1) / 2  # the env's, not SAC's reward_scale (10) times it
        assert r["terminated"] == r["success"] == (length % 2 == 1) and r["truncated"] == (not r["terminated"])
        assert "collision" not in r and "obstacles_passed" not in r  # the env reports neither
    for d in range(n):
        mine = [r for r in rows if r["drone"] == d]
        assert mine
        # Episode k ends L_1 + ... + L_k decisions and k - 1 reset steps into the run.
        assert [r["env_step"] for r in mine] == (n * (np.cumsum([r["length"] + 1 for r in mine]) - 1)).tolist()


def _cfg(**kw):
    base = dict(num_drones=4, total_steps=4 * 12 * 4, iters_per_chunk=12, random_steps=0, replay_size=4 * 32,
                eval_every=2, eval_episodes=4, checkpoint_replay=True, env=dict(max_steps=3),
                net=dict(arch="mlp", mlp_hidden=16), sac=dict(batch_size=8, window=2, grad_updates_per_step=0,
                                                              n_step=1))
    return probe_config(base, **kw)


class Stop(Exception):
    pass


def test_a_run_writes_each_ended_episode_once_across_a_resume(tmp_path):
    """Four chunks of 12 steps of 4 drones, cut after chunk 2 (its rows written, its last
    checkpoint chunk 1's), then resumed: episodes.jsonl holds every episode that ended, each
    once, numbered in order; the resume drops chunk 2's rows and flies them again."""
    cfg, run = _cfg(), tmp_path / "r"

    def stop_at_2(row, n):
        if row["chunk"] == 2:
            raise Stop

    with pytest.raises(Stop):
        runner.fit(cfg, run, env=Ending(3), progress=stop_at_2)
    cut = logs.read_episodes(run)
    assert {r["chunk"] for r in cut} == {0, 1, 2}
    _, rows = runner.fit(cfg, run, resume=True, env=Ending(3))
    episodes = logs.read_episodes(run / logs.EPISODES)
    assert [r["episode"] for r in episodes] == list(range(len(episodes)))
    assert [sum(e["chunk"] == r["chunk"] for e in episodes) for r in rows] == [r["chunk/episodes"] for r in rows]
    assert [r["chunk"] for r in rows] == [0, 1, 2, 3] and sum(r["chunk/episodes"] for r in rows) > 4 * 8
    _check_rows(episodes, 4)
    assert episodes[: len(cut)] == cut  # chunk 2 flown again as the cut run flew it

    # PPO's chunk logs the same episodes (the env ignores the actions; both learners reset the
    # drones from the same key), from its rollouts of 4 decisions.
    ppo = C.preset("cpu_ppo", num_drones=4, total_steps=4 * 12, iters_per_chunk=12, env=dict(max_steps=3),
                   net=dict(mlp_hidden=16), ppo=dict(rollout_steps=4, minibatch_size=16, epochs=1))
    tr = T.make_train(ppo, Ending(3))
    _, m = tr.run_chunk(tr.init(jax.random.PRNGKey(cfg.seed)))
    got, dropped = EL.host_rows(jax.device_get(m[T.EPISODE_LOG]))
    assert dropped == 0 and len(got) == float(m["chunk/episodes"])
    assert got == [{k: v for k, v in r.items() if k not in ("episode", "chunk")} for r in episodes if r["chunk"] == 0]


def _rows(returns):
    return [{"return": float(r), "env_step": 10 * (i + 1)} for i, r in enumerate(returns)]


def test_the_return_plateau_rule_on_curves_of_known_answer():
    # 300 episodes at 0, then 700 at 50: plateau 50 (the last 10%), a rise of 50 from the first
    # window's 0, so a band of 5; the moving mean of 100 is 50 (k - 300) / 100 from episode 300
    # on, inside the band from k = 390.
    step = np.r_[np.zeros(300), np.full(700, 50.0)]
    got = plots.return_plateau(_rows(step))
    assert got == {"episodes": 390, "env_steps": 3900, "plateau": 50.0, "tolerance": 5.0, "window": 100}
    # The reward's offset and scale change neither the episode nor, but for the scale, the band.
    moved = plots.return_plateau(_rows(3.0 * step - 20.0))
    assert (moved["episodes"], moved["plateau"], moved["tolerance"]) == (390, 130.0, 15.0)
    # A dip of 20 episodes at 0 after it: the moving mean leaves the band while more than 10
    # of its 100 episodes are the dip's (it falls to 40), so convergence comes after the dip
    # has left (the mean is outside at episodes 611 to 709).
    dip = step.copy()
    dip[600:620] = 0.0
    assert plots.return_plateau(_rows(dip))["episodes"] == 710
    # A band of 25% (12.5): the dip stays inside it, and the rise is inside from 37.5 on.
    assert plots.return_plateau(_rows(dip), rtol=0.25)["episodes"] == 375
    # A curve that has not held its plateau for the last tenth it is measured over (it falls to
    # 0 for the last 30: plateau 35, and the moving mean is 50 until episode 970), or one
    # shorter than the window: not converged.
    end = step.copy()
    end[-30:] = 0.0
    assert plots.return_plateau(_rows(end)) is None
    assert plots.return_plateau(_rows(step[:99])) is None
    # A window of 10, the plateau over the last half, a band of 5 + 1: inside from 44 on, k = 300 + 9.
    assert plots.return_plateau(_rows(step), window=10, tail=0.5, atol=1.0)["episodes"] == 309
    assert plots.plateau_window(16) == 100 and plots.plateau_window(1024) == 1024


def test_train_py_closes_with_both_convergences(tmp_path):
    cli = script("train")
    assert cli._convergence_line(tmp_path, 16, []) == ("convergence: training return not settled on a plateau over 0 "
                                                       "episodes (window 100); eval success never reached 0.9")
    step = np.r_[np.zeros(300), np.full(700, 50.0)]
    logs.write_rows(tmp_path / logs.EPISODES, [{"episode": i, "chunk": 0, **r} for i, r in enumerate(_rows(step))])
    # Three calls (a start, two resumes) whose start-ups `wall_s` leaves out: the two before
    # the 90% evaluation count, 30.2 + 12.6 s; the third's came after it.
    rows = [{"chunk": 0, "env_steps": 4000, "wall_s": 10.0, "chunk/episodes": 500.0, "eval/success_rate": 0.5,
             "time/startup_s": 30.2},
            {"chunk": 1, "env_steps": 8000, "wall_s": 21.4, "chunk/episodes": 500.0, "eval/success_rate": 0.95,
             "time/startup_s": 12.6},
            {"chunk": 2, "env_steps": 12000, "wall_s": 30.0, "chunk/episodes": 0.0, "eval/success_rate": 1.0,
             "time/startup_s": 7.0}]
    assert cli._convergence_line(tmp_path, 16, rows) == (
        "convergence: training return on its plateau (50.0 +- 5.0) from episode 390 of 1,000 (env step 3,900); "
        "eval success >= 0.9 first at env step 8,000, 21 s of training after 43 s of start-up")
    # Rows recorded before start-ups were: the time to 90% alone.
    old = [{k: v for k, v in r.items() if k != "time/startup_s"} for r in rows]
    assert cli._convergence_line(tmp_path, 16, old).endswith("eval success >= 0.9 first at env step 8,000, 21 s")
