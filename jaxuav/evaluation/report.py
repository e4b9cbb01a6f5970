"""Deterministic evaluation (paper 6.2): recorded episodes, summaries, where episodes end.

`fly` runs `episodes` of a policy in parallel (each its own start and, for a family, its own
layout) with `envs.rollout.rollout`, the rollout training's evaluation uses too, and returns
numpy records. A policy is `agents.policy.deterministic_policy` of a trained actor (restored
by `evaluation.restore.load`) or `envs.expert.expert_policy`. `suite_table` and
`suite_markdown` make a suite's table (`eval.py --suite`) from its corridors' summaries.
"""

from __future__ import annotations

import functools
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from jaxuav.envs.corridor import REWARD_TERMS, CorridorEnv
from jaxuav.envs.rollout import rollout
from jaxuav.sim import flight
from jaxuav.sim.geometry import body_euler


class EvalError(RuntimeError):
    """Evaluation cannot run as asked (checkpoint/scene mismatch, unwritable output)."""


def _record(s, a, s2, action_scale: float = 1.0):
    """What eval.py keeps of each decision of an episode; `command` in m/s, the action
    times the env's `action_scale`."""
    d = s2.pipeline_state
    return {
        "pos": flight.position(d), "vel": flight.velocity(d), "quat": flight.quaternion(d), "command": a * action_scale,
        "reward": s2.reward, "reward_terms": jnp.stack([s2.metrics[f"reward/{n}"] for n in REWARD_TERMS]),
        "done": s2.done, "truncation": s2.info["truncation"], "clearance": s2.info["clearance"],
    }


def fly(env: CorridorEnv, policy, key, episodes: int) -> dict:
    """`episodes` deterministic episodes of `policy` (`envs.rollout`'s `(init, act)`) in
    `env`, recorded -> dict of numpy arrays: per-step arrays [E, T] / [E, T, k] with T =
    env.config.max_steps (`valid` False past an episode's end), `end_step` [E] each episode's
    first done step (T - 1 if none), `final` the episode metrics there, the starts
    (`pos0`, `vel0`, `quat0`) and `layouts` as flown."""
    record = functools.partial(_record, action_scale=env.action_scale)
    run = jax.jit(lambda k: rollout(env, policy, k, episodes, env.config.max_steps, record=record))
    out = run(key)
    rec = {k: np.asarray(v) for k, v in out["records"].items()}
    rec["valid"] = np.asarray(out["valid"])
    rec["end_step"] = np.asarray(out["end_step"])
    s0 = out["initial"].pipeline_state
    rec["pos0"], rec["vel0"] = np.asarray(flight.position(s0)), np.asarray(flight.velocity(s0))
    rec["quat0"] = np.asarray(flight.quaternion(s0))
    rec["final"] = {k: np.asarray(v) for k, v in out["final"].items()}
    rec["layouts"] = jax.tree.map(np.asarray, out["initial"].info["layout"])
    return rec


def trajectories(rec) -> dict:
    """Per-episode arrays with the start prepended: pos/vel/euler [E, T+1, 3], NaN after the end."""
    valid = rec["valid"]
    def full(x0, x):
        a = np.concatenate([x0[:, None], x], axis=1).astype(np.float32)
        mask = np.concatenate([np.ones_like(valid[:, :1]), valid], axis=1)
        a[~mask.astype(bool)] = np.nan
        return a
    euler = np.asarray(body_euler(jnp.asarray(rec["quat"])))
    euler0 = np.asarray(body_euler(jnp.asarray(rec["quat0"])))
    return {"pos": full(rec["pos0"], rec["pos"]), "vel": full(rec["vel0"], rec["vel"]),
            "euler": full(euler0, euler)}


def _non_finite(f) -> np.ndarray:
    """Episodes ended by a NaN or infinite action or state; none where `f` predates the metric."""
    return np.asarray(f.get("episode/non_finite", np.zeros_like(f["episode/success"]))) > 0


def summarize(rec, env: CorridorEnv) -> dict:
    """The paper's test statistics over the episodes of one scene flown in `env`, with their
    `endings`."""
    decision_dt = env.decision_dt
    f = rec["final"]
    success = f["episode/success"] > 0
    collision = f["episode/collision"] > 0
    timeout = f["episode/timeout"] > 0
    non_finite = _non_finite(f)
    tr = trajectories(rec)
    vel = tr["vel"]
    speed = np.linalg.norm(vel, axis=-1)
    # A terminated episode's last step ends at its event's substep, a fraction of a decision:
    # its velocity change is no decision's acceleration, so acceleration and jerk leave it out.
    # Every episode ends by max_steps (the rollout's length), so all but the timeouts terminated.
    vel_full = vel.copy()
    vel_full[~timeout, rec["end_step"][~timeout] + 1] = np.nan
    acc = np.diff(vel_full, axis=1) / decision_dt
    jerk = np.linalg.norm(np.diff(acc, axis=1) / decision_dt, axis=-1)
    euler = tr["euler"]
    ttg = f["episode/time_to_goal"][success]

    def stat(x):
        x = np.asarray(x, float)
        x = x[np.isfinite(x)]
        return float(x.mean()) if x.size else None

    return {
        "episodes": int(success.size),
        "success_rate": float(success.mean()),
        "collision_rate": float(collision.mean()),
        "timeout_rate": float(timeout.mean()),
        "non_finite_rate": float(non_finite.mean()),
        "other_termination_rate": float((~success & ~collision & ~timeout & ~non_finite).mean()),
        "time_to_goal_mean_s": float(ttg.mean()) if ttg.size else None,
        "time_to_goal_p95_s": float(np.percentile(ttg, 95)) if ttg.size else None,
        # over successes, like time to goal: a crash cut short is not a shorter path
        "path_length_mean_m": float(f["episode/path_length"][success].mean()) if success.any() else None,
        "mean_speed_mps": stat(speed),
        "min_clearance_m": float(f["episode/min_clearance"].min()),
        "min_clearance_mean_m": float(f["episode/min_clearance"].mean()),
        "mean_jerk_mps3": stat(jerk),
        "roll_std_deg": stat(np.nanstd(np.rad2deg(euler[..., 0]), axis=1)),
        "pitch_std_deg": stat(np.nanstd(np.rad2deg(euler[..., 1]), axis=1)),
        "obstacles_passed_mean": float(f["episode/obstacles_passed"].mean()),
        # A pool's corridors hold a drawn number of its obstacles: their mean over the episodes.
        "obstacles": (float(layout_present(rec["layouts"]).sum(axis=-1).mean()) if env.world.is_pool
                      else len(env.world.scene.obstacles)),
        "return_mean": float(f["episode/return"].mean()),
        "endings": endings(rec, env.world.scene),
    }


OUTCOMES = ("success", "collision", "non-finite state", "timeout", "other")


def outcomes(success, collision, non_finite, timeout) -> np.ndarray:
    """Each episode's ending, one of OUTCOMES, from its final flags [E] (> 0: set): the first
    that holds in that order (a collision at the step limit is a collision). 'other' is an
    episode that left the corridor's bounds or ended by a rule none of the flags name."""
    flags = [np.asarray(x) > 0 for x in (success, collision, non_finite, timeout)]
    return np.select(flags, OUTCOMES[:4], OUTCOMES[4])


def endings(rec, scene) -> list[dict]:
    """Where the episodes ended, one row per (outcome, obstacles passed, next obstacle): how
    many, and the mean and range of their final positions [x, y, z]. Obstacles count in the
    order their far edges are crossed (eq. 25), which is not always the scene file's (a file
    need not list them by y; a family's ranges can reorder them), so the next obstacle is
    found per episode from its own layout: the first one by far edge not yet passed, named by
    its 1-based place in the file and its kind, so a collision row says which obstacle the
    drones were flying at; None (and kind None) once every obstacle is behind. `scene` is the
    `scene.Scene` flown, `rec["layouts"]` the episodes' layouts. Rows run from the most
    episodes to the fewest."""
    f = rec["final"]
    outcome = outcomes(f["episode/success"], f["episode/collision"], _non_finite(f), f["episode/timeout"])
    passed = np.asarray(f["episode/obstacles_passed"]).round().astype(int)
    end = rec["pos"][np.arange(passed.size), rec["end_step"]]
    far = np.asarray(rec["layouts"].obstacle_y)[..., 1].reshape(passed.size, -1)  # [episodes, N_b], file order
    present = layout_present(rec["layouts"]).reshape(far.shape)
    # A pool's obstacles not drawn (parked behind the back wall) come last, never next.
    by_far = np.argsort(np.where(present, far, np.inf), axis=1, kind="stable")
    nxt = np.full(passed.size, -1)  # -1: every obstacle behind
    ahead = passed < present.sum(axis=1)
    nxt[ahead] = by_far[ahead, passed[ahead]]
    rows = []
    for o, k, i in sorted(set(zip(outcome.tolist(), passed.tolist(), nxt.tolist()))):
        sel = (outcome == o) & (passed == k) & (nxt == i)
        e = end[sel]
        rows.append({"outcome": o, "episodes": int(sel.sum()), "obstacles_passed": k,
                     "next_obstacle": i + 1 if i >= 0 else None,
                     "next_kind": scene.obstacles[i].kind if i >= 0 else None,
                     "end_mean": [round(float(v), 3) for v in e.mean(axis=0)],
                     "end_min": [round(float(v), 3) for v in e.min(axis=0)],
                     "end_max": [round(float(v), 3) for v in e.max(axis=0)]})
    return sorted(rows, key=lambda r: -r["episodes"])


def layout_present(layouts) -> np.ndarray:
    """[..., N_b] bool: which obstacles each of `layouts` holds (a pool's draw; every one for a
    scene without a pool, and for layouts recorded before pools were)."""
    oy = np.asarray(layouts.obstacle_y)
    present = getattr(layouts, "obstacle_present", None)
    return np.ones(oy.shape[:-1], bool) if present is None else np.asarray(present, bool)


def ending_line(name: str, row: dict, episodes: int) -> str:
    """One `endings` row in words, e.g. 'env1: 32 of 32 ended in a collision before obstacle 3
    (window), at x 0.05, y 23.76, z 2.50 on average'."""
    where = (f"before obstacle {row['next_obstacle']} ({row['next_kind']})" if row["next_obstacle"]
             else "after the last obstacle")
    x, y, z = row["end_mean"]
    return (f"{name}: {row['episodes']} of {episodes} ended in a {row['outcome']} {where}, "
            f"at x {x:.2f}, y {y:.2f}, z {z:.2f} on average")


def npz_arrays(name: str, rec) -> dict:
    """trajectories.npz entries of one scene: `episode_arrays` under keys '<scene>.<field>'."""
    return {f"{name}.{k}": v for k, v in episode_arrays(rec).items()}


def episode_arrays(rec) -> dict:
    """One scene's recorded episodes as trajectories.npz keeps them, by field; per-step fields
    [E, T] past an episode's end are NaN (done and truncation 0), like `trajectories`'
    positions."""
    tr = trajectories(rec)
    valid = rec["valid"].astype(bool)

    def blank(x, fill):  # steps past an episode's end are not its own (`rollout`)
        x = np.array(x, np.float32)
        x[~valid] = fill
        return x

    return {
        "pos": tr["pos"], "vel": tr["vel"], "euler": tr["euler"],
        "command": blank(rec["command"], np.nan), "reward": blank(rec["reward"], np.nan),
        "reward_terms": blank(rec["reward_terms"], np.nan), "done": blank(rec["done"], 0.0),
        "truncation": blank(rec["truncation"], 0.0), "valid": valid,
        "clearance": blank(rec["clearance"], np.nan),
        "success": rec["final"]["episode/success"].astype(np.float32),
        "collision": rec["final"]["episode/collision"].astype(np.float32),
        "timeout": rec["final"]["episode/timeout"].astype(np.float32),
        "non_finite": _non_finite(rec["final"]).astype(np.float32),
        # Each episode's obstacles as flown (a family draws new ones per episode), to draw
        # the trajectories over (`plots.compare_trajectories`, `plots.views_figure`).
        "layout_geom_pos": np.asarray(rec["layouts"].geom_pos, np.float32),
        "layout_geom_quat": np.asarray(rec["layouts"].geom_quat, np.float32),
        "layout_geom_size": np.asarray(rec["layouts"].geom_size, np.float32),
        "layout_obstacle_y": np.asarray(rec["layouts"].obstacle_y, np.float32),
        "layout_obstacle_present": layout_present(rec["layouts"]),
    }


SUITE_RATES = ("success_rate", "collision_rate", "timeout_rate", "other_rate")


def suite_table(scenes: dict) -> dict:
    """A suite's table from `summarize`'s rows of its corridors (keyed by name, in order):
    per corridor its outcome rates (`other_rate`: a non-finite state, leaving the corridor or
    its altitude band, a tilt past the limit), the obstacles passed (mean over episodes) of its
    `obstacles`, that share, and the mean time to goal over its successes; and the mean row,
    each column's mean over the corridors. A corridor without a success has no time to goal,
    nor one without obstacles a share: the mean row's are over the others, and
    `time_to_goal_corridors` says over how many."""
    rows = []
    for name, s in scenes.items():
        n = s["obstacles"]
        rows.append({
            "corridor": name, "episodes": s["episodes"],
            "success_rate": s["success_rate"], "collision_rate": s["collision_rate"], "timeout_rate": s["timeout_rate"],
            "other_rate": s["non_finite_rate"] + s["other_termination_rate"],
            "obstacles_passed_mean": s["obstacles_passed_mean"], "obstacles": n,
            "obstacles_passed_share": s["obstacles_passed_mean"] / n if n else None,
            "time_to_goal_mean_s": s["time_to_goal_mean_s"],
        })

    def mean(key):
        v = [r[key] for r in rows if r[key] is not None]
        return (float(np.mean(v)) if v else None), len(v)

    row = {k: mean(k)[0] for k in (*SUITE_RATES, "obstacles_passed_mean", "obstacles", "obstacles_passed_share")}
    row["time_to_goal_mean_s"], row["time_to_goal_corridors"] = mean("time_to_goal_mean_s")
    return {"corridors": rows, "mean": {"corridor": "mean", **row}}


def suite_markdown(table: dict, title: str) -> str:
    """`suite_table`'s table as a markdown section headed `title`."""
    def cells(r, count_format):
        n = r["obstacles"]  # a pool's corridor: the mean number drawn, not an integer
        passed = f"{r['obstacles_passed_mean']:.2f} of {n:{count_format if isinstance(n, int) else '.2f'}}"
        share = "-" if r["obstacles_passed_share"] is None else f"{r['obstacles_passed_share']:.0%}"
        ttg = "-" if r["time_to_goal_mean_s"] is None else f"{r['time_to_goal_mean_s']:.1f}"
        return [f"{r[k]:.2f}" for k in SUITE_RATES] + [passed, share, ttg]

    lines = [f"# {title}", "",
             "| corridor | success | collision | timeout | other | obstacles passed | share passed | time to goal s |",
             "|---|---|---|---|---|---|---|---|"]
    lines += ["| " + " | ".join([r["corridor"], *cells(r, "d")]) + " |" for r in table["corridors"]]
    m, n = table["mean"], len(table["corridors"])
    last = cells(m, ".2f")
    if m["time_to_goal_corridors"] < n and m["time_to_goal_mean_s"] is not None:
        last[-1] += f" ({m['time_to_goal_corridors']} of {n} corridors)"
    lines.append("| **mean** | " + " | ".join(last) + " |")
    return "\n".join(lines) + "\n"


def write_summary(path, summary: dict):
    pathlib.Path(path).write_text(json.dumps(summary, indent=1, sort_keys=True))
