"""An experiment's results: one table row per algorithm (and variant), corridor and
observation mode over its seeds (markdown and JSON), and the paper's training-curve figures (Figs. 12, 15-16)
redrawn with a band over the seeds.

Every figure of a row comes from its runs' own metrics.jsonl:
  * final: the run's own last evaluation (its deterministic episodes at the end of training),
    not its best checkpoint's;
  * 90%: the first evaluation with a success rate of 0.9 or more (`plots.convergence`), in env
    steps (all drones), wall-clock seconds (`wall_s`: the compiles and `init` included, the
    start-up before them not) and training episodes ended by then; "never" when no evaluation
    got there;
  * plateau: the paper's episodes to convergence, the episode from which the training
    return stays on its plateau (`plots.return_plateau` over episodes.jsonl, the rule of
    docs/training.md "Episodes to convergence"); "none" when it did not settle;
  * obstacles: the final evaluation's mean obstacles passed, of the corridor's count;
  * test flights (with the spec's `test_episodes`): eval.py's statistics of the run's best
    checkpoint (`report.summarize`, the paper's Figs. 13-14 and 17-18 in numbers): success,
    mean speed, mean jerk (how smoothly it flies) and the roll and pitch spread;
  * generalisation (runs trained with `eval_scenes`): the last evaluation's success on each
    entry of `eval_scenes`, a suite's as the mean over its corridors and its worst corridor,
    and generalisation-<corridor>-<obs>.png (`plots.generalisation_curves`).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from jaxuav.evaluation import plots
from jaxuav.experiments.run import command, read_status, test_command
from jaxuav.experiments.spec import Spec
from jaxuav.sim import scene as sc
from jaxuav.training.logs import read_episodes, read_metrics


def seed_result(run_dir: pathlib.Path) -> dict:
    """One run's figures (module docstring); {'status': 'missing'} before it has any row."""
    rows = read_metrics(run_dir / "metrics.jsonl")
    evals = [r for r in rows if "eval/success_rate" in r]
    status = read_status(run_dir).get("status", "not run")
    if not evals:
        return {"status": status if rows else "missing"}
    last = evals[-1]
    reached = plots.convergence(rows)
    episodes = read_episodes(run_dir / "episodes.jsonl")
    try:
        drones = json.loads((run_dir / "config.json").read_text())["num_drones"]
    except (OSError, ValueError, KeyError):
        drones = 1
    plateau = plots.return_plateau(episodes, plots.plateau_window(drones)) if episodes else None
    return {"status": status, "test": test_result(run_dir), "env_steps": rows[-1]["env_steps"], "wall_s": rows[-1]["wall_s"],
            "final_success": last["eval/success_rate"], "final_obstacles": last.get("eval/obstacles_passed"),
            "best_success": max(r["eval/success_rate"] for r in evals), "evaluations": len(evals),
            "to_90": reached, "episodes": len(episodes), "plateau": plateau,
            "eval_scenes": scenes_result(run_dir, rows)}


def scenes_result(run_dir: pathlib.Path, rows: list[dict]) -> dict:
    """{entry: {'mean', 'worst', 'worst_scene', 'scenes': {corridor: success}}} of the run's
    last evaluation on its `eval_scenes`, one item per entry of its config's list (a suite's
    corridors together); {} for a run without them. Entries that no longer resolve (a suite
    renamed or moved since the run) share one item, named after them and in the place of the
    first, of the corridors the row holds that no other entry claims."""
    last = next((r for r in reversed(rows) if "eval_scenes/success_rate" in r), None)
    if last is None:
        return {}
    try:
        entries = json.loads((run_dir / "config.json").read_text())["eval_scenes"]
    except (OSError, ValueError, KeyError):
        return {}
    prefix, suffix = "eval_scenes/", "/success_rate"
    # Each corridor's key, not the mean's ("eval_scenes/success_rate", too short to hold a name).
    held = {k[len(prefix):-len(suffix)]: v for k, v in last.items()
            if k.startswith(prefix) and k.endswith(suffix) and len(k) > len(prefix) + len(suffix)}
    groups, lost = [], []
    for entry in entries:
        try:
            suite, files = sc.entry_scenes(entry)
        except (OSError, sc.SceneError):
            if not lost:
                groups.append((None, None))  # the place of the first entry that no longer resolves
            lost.append(str(entry))
            continue
        groups.append((entry if suite else files[0].stem, [f.stem for f in files]))
    claimed = {c for _, corridors in groups if corridors for c in corridors}
    out = {}
    for name, corridors in groups:
        if corridors is None:
            name, corridors = " + ".join(lost), [c for c in held if c not in claimed]
        got = {c: held[c] for c in corridors if c in held}
        if got:
            worst = min(got, key=got.get)
            out[name] = {"mean": float(np.mean(list(got.values()))), "worst": got[worst], "worst_scene": worst,
                         "scenes": got}
    return out


TEST = ("success_rate", "mean_speed_mps", "mean_jerk_mps3", "roll_std_deg", "pitch_std_deg")


def test_result(run_dir: pathlib.Path) -> dict | None:
    """The run's test flights' TEST statistics (its test/summary.json, one scene), or None."""
    try:
        summary = json.loads((run_dir / "test" / "summary.json").read_text())
        scene = next(iter(summary["scenes"].values()))
    except (OSError, ValueError, KeyError, StopIteration):
        return None
    return {k: scene.get(k) for k in TEST}


def summarize(spec: Spec, out) -> dict:
    """{'name', 'rows': [{'algorithm', 'variant', 'label', 'scene', 'obs', 'command', 'seeds': {seed: result},
    'final_success_mean', 'reached_90'}]} for every row of the grid, in the spec's order."""
    out = pathlib.Path(out)
    rows = []
    for cells in spec.rows():
        algorithm, variant, scene, obs = cells[0].group
        seeds = {c.seed: seed_result(spec.run_dir(c, out)) for c in cells}
        # The row's command: with S for the seed, in its --seed and its run directory, or its
        # seeds' one program.
        each = cells[0] if spec.seeds_in_one_program else dataclasses.replace(cells[0], seed="S")
        done = [r for r in seeds.values() if "final_success" in r]
        rows.append({
            "algorithm": algorithm, "variant": variant, "label": cells[0].label, "scene": scene, "obs": obs,
            "command": command(spec, each, out),
            **({"test_command": test_command(spec, dataclasses.replace(cells[0], seed="S"), out)}
               if spec.test_episodes else {}),
            "seeds": seeds,
            "final_success_mean": float(np.mean([r["final_success"] for r in done])) if done else None,
            "reached_90": sum(r["to_90"] is not None for r in done),
            "runs_with_results": len(done),
        })
    # The eval_scenes entries of any run, in order of first appearance: the table's columns.
    entries = list(dict.fromkeys(e for row in rows for r in row["seeds"].values() for e in r.get("eval_scenes", {})))
    return {"name": spec.name, "spec": spec.source, "seeds": list(spec.seeds), "rows": rows,
            "test_episodes": spec.test_episodes, "eval_scenes": entries}


def _each(seeds: dict, fmt) -> str:
    return " / ".join(fmt(r) for r in seeds.values())


def _final(r: dict) -> str:
    return f"{r['final_success']:.2f}" if "final_success" in r else r["status"]


def _to(field: str, fmt: str):
    def f(r: dict) -> str:
        if "final_success" not in r:
            return r["status"]
        return "never" if r["to_90"] is None else fmt.format(r["to_90"][field])
    return f


def markdown(summary: dict) -> str:
    """The table: a row per algorithm (and variant), corridor and mode; per-seed figures in seed order,
    separated by '/'; each row's command below it, with S for the seed."""
    seeds = "/".join(str(s) for s in summary["seeds"])
    head = (f"| row | algorithm | corridor | obs | final success (seeds {seeds}) | mean | reached 90% | "
            f"env steps to 90% | wall s to 90% | episodes to 90% | episodes to the return plateau | "
            f"final obstacles passed | env steps run |")
    tests = summary.get("test_episodes")
    if tests:
        head += (f" test success ({tests} episodes) | test speed m/s | test jerk m/s^3 | "
                 f"test roll / pitch std deg |")
    entries = summary.get("eval_scenes", [])
    for e in entries:
        head += f" final success on {e} |"
    lines = [head, "|" + "---|" * head.count(" | ") + "---|"]
    for i, row in enumerate(summary["rows"], 1):
        s = row["seeds"]
        mean = "-" if row["final_success_mean"] is None else f"{row['final_success_mean']:.2f}"
        lines.append(
            f"| {i} | {row['label']} | {row['scene']} | {row['obs']} | {_each(s, _final)} | {mean} | "
            f"{row['reached_90']} of {len(s)} | {_each(s, _to('env_steps', '{:,}'))} | "
            f"{_each(s, _to('wall_s', '{:.0f}'))} | {_each(s, _to('episodes', '{:,.0f}'))} | {_each(s, _plateau)} | "
            f"{_each(s, lambda r: _fmt(r.get('final_obstacles')) if 'final_success' in r else r['status'])} | "
            f"{_each(s, _steps_run)} |" + (f" {_each(s, _test('success_rate', '{:.2f}'))} | "
                                          f"{_each(s, _test('mean_speed_mps', '{:.2f}'))} | "
                                          f"{_each(s, _test('mean_jerk_mps3', '{:.1f}'))} | "
                                          f"{_each(s, _attitude)} |" if tests else "")
            + "".join(f" {_each(s, _on(e))} |" for e in entries))
    lines += ["", "```"]
    for i, row in enumerate(summary["rows"], 1):
        lines += [f"{i:>3}  {row['command']}"] + ([f"     {row['test_command']}"] if "test_command" in row else [])
    lines += ["```"]
    return "\n".join(lines) + "\n"


def _on(entry: str):
    """A seed's final success on one eval_scenes entry: a suite's mean and its worst corridor."""
    def f(r: dict) -> str:
        if "final_success" not in r:
            return r["status"]
        got = r.get("eval_scenes", {}).get(entry)
        if got is None:
            return "-"
        if len(got["scenes"]) == 1:
            return f"{got['mean']:.2f}"
        return f"{got['mean']:.2f} (worst {got['worst']:.2f}, {got['worst_scene']})"
    return f


def _test(field: str, fmt: str):
    def f(r: dict) -> str:
        t = r.get("test")
        return "-" if t is None or t.get(field) is None else fmt.format(t[field])
    return f


def _attitude(r: dict) -> str:
    t = r.get("test")
    if t is None or t.get("roll_std_deg") is None:
        return "-"
    return f"{t['roll_std_deg']:.1f}, {t['pitch_std_deg']:.1f}"


def _plateau(r: dict) -> str:
    if "final_success" not in r:
        return r["status"]
    if not r.get("episodes"):
        return "-"  # a run without episodes.jsonl
    return "none" if r["plateau"] is None else f"{r['plateau']['episodes']:,}"


def _steps_run(r: dict) -> str:
    return f"{r['env_steps']:,}" if "env_steps" in r else "-"


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def figures(spec: Spec, out) -> list[pathlib.Path]:
    """curves-<corridor>-<obs>.png: `plots.training_curves` of every algorithm's (and variant's)
    seeds on one corridor and mode, each one colour, its mean and min-max band over seeds; and
    where some of them evaluated on eval_scenes, generalisation-<corridor>-<obs>.png: their
    held-out success against env steps and wall-clock (`plots.generalisation_curves`)."""
    out = pathlib.Path(out)
    paths = []
    for scene in dict.fromkeys(c.scene_name for c in spec.cells()):
        for obs in spec.obs:
            cells = [c for c in spec.cells() if c.scene_name == scene and c.obs == obs]
            runs = [(read_metrics(spec.run_dir(c, out) / "metrics.jsonl"), c.label) for c in cells]
            runs = [(r, g) for r, g in runs if r]
            if not runs:
                continue
            path = out / f"curves-{scene}-{obs}.png"
            dirs = [spec.run_dir(c, out) for c in cells]
            obstacles = next((plots.run_obstacles(d) for d in dirs if d.is_dir()), None)
            plots.training_curves([r for r, _ in runs], path, labels=[g for _, g in runs], groups=[g for _, g in runs],
                                  obstacles=obstacles)
            paths.append(path)
            held = [(r, g) for r, g in runs if any("eval_scenes/success_rate" in row for row in r)]
            if held:
                path = out / f"generalisation-{scene}-{obs}.png"
                plots.generalisation_curves([r for r, _ in held], path, groups=[g for _, g in held])
                paths.append(path)
    return paths


def write(spec: Spec, out) -> list[pathlib.Path]:
    """results.md, results.json and the figures into `out`; their paths."""
    out = pathlib.Path(out)
    summary = summarize(spec, out)
    md, js = out / "results.md", out / "results.json"
    md.write_text(f"# {spec.name}\n\nFrom {spec.source}; every row's runs are in this folder.\n\n" + markdown(summary))
    js.write_text(json.dumps(summary, indent=1) + "\n")
    return [md, js, *figures(spec, out)]
