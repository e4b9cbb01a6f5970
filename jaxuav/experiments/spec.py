"""An experiment's grid, algorithms x corridors x observation modes x seeds, read from a TOML
file and checked whole before anything runs (`python -m jaxuav.experiments SPEC.toml`):

    name = "paper_sensor"                            # the default output folder: runs/<name>
    algorithms = ["gtrxl_sac", "sac", "gtrxl_ppo", "ppo"]   # the paper's four (ALGORITHMS)
    scenes = ["env1", "env2", "env3"]                # names in scenes/ or .toml paths
    obs = ["sensor"]                                 # sensor | multimodal
    seeds = [0, 1, 2]
    steps = 1228800                                  # optional: env steps of each run
    minutes = 5                                      # optional: each run's wall-clock limit
    preset = "gpu"                                   # optional: else train.py's default
    set = ["demos=64"]                               # optional: --set for every run
    test_episodes = 64                               # optional: each trained run's test flights
                                                     #   (eval.py, its best checkpoint)
    seeds_in_one_program = true                      # optional: a row's seeds trained together,
                                                     #   one `train.py --seeds` each (one device)

    [algorithm.ppo]                                  # optional, one table per algorithm:
    preset = "gpu_ppo"                               #   its preset, and --set after the above
    set = ["ppo.epochs=8"]

    [variant.base]                                   # optional, one table per variant: every
    set = []                                         #   algorithm, corridor, mode and seed runs
    [variant.reward_scale]                           #   once per variant, its --set last
    set = ["sac.reward_scale=10"]                    #   (an ablation: experiments/paper_ablation.toml)

Every run is one `python train.py` command (`Spec.train_args`), or with
`seeds_in_one_program` every row of seeds is (`Spec.row_args`: `--seeds`, their runs in
`<row>/s<seed>`), so each cell of the tables names the command that reproduces it. Bad
input is refused in one line naming the file, the field and the value; every run's whole
config is built here, so a bad `--set` fails before the first run starts, not hours later.
"""

from __future__ import annotations

import dataclasses
import itertools
import pathlib
import re
import tomllib

from jaxuav.fields import ConfigError
from jaxuav.sim.scene import SceneError, config_name, scene_path
from jaxuav.training import config as C

# name: (algo, net.arch), as the paper names them (section 5: SAC and PPO are the MLP agents)
ALGORITHMS = {"gtrxl_sac": ("sac", "gtrxl"), "sac": ("sac", "mlp"), "gtrxl_ppo": ("ppo", "gtrxl"), "ppo": ("ppo", "mlp")}
LABELS = {"gtrxl_sac": "GTrXL-SAC", "sac": "SAC", "gtrxl_ppo": "GTrXL-PPO", "ppo": "PPO"}
OBS = ("sensor", "multimodal")
_KEYS = ("name", "algorithms", "scenes", "obs", "seeds", "steps", "minutes", "preset", "set", "test_episodes",
         "seeds_in_one_program", "algorithm", "variant")
# The config paths the grid sets itself (and its own fields for them): a `set` may not.
_OWNED = {"algo": "algorithms", "net.arch": "algorithms", "env.obs": "obs", "seed": "seeds", "scene": "scenes",
          "total_steps": "steps", "net": "algorithms (set net.* fields one by one)",
          "env": "obs (set env.* fields one by one)"}


class ExperimentError(ValueError):
    """A spec that cannot run: one line naming the file, the field and the value."""


@dataclasses.dataclass(frozen=True)
class Cell:
    """One run of the grid."""

    algorithm: str
    scene: str  # as the spec names it
    obs: str
    seed: int
    variant: str = ""  # "" in a spec without variants

    @property
    def group(self) -> tuple[str, str, str, str]:
        """The table row this run is a seed of."""
        return self.algorithm, self.variant, self.scene_name, self.obs

    @property
    def label(self) -> str:
        """The algorithm as the paper names it, and the variant after it."""
        return LABELS[self.algorithm] + (f" [{self.variant}]" if self.variant else "")

    @property
    def scene_name(self) -> str:
        return pathlib.Path(self.scene).stem

    @property
    def row_name(self) -> str:
        """Its table row's name: the algorithm, variant, corridor and mode."""
        variant = f"-{self.variant}" if self.variant else ""
        return f"{self.algorithm}{variant}-{self.scene_name}-{self.obs}"

    @property
    def name(self) -> str:
        """The run's name (its run directory's, one seed to a process: `Spec.run_dir`)."""
        return f"{self.row_name}-s{self.seed}"


@dataclasses.dataclass(frozen=True)
class Spec:
    name: str
    algorithms: tuple[str, ...]
    scenes: tuple[str, ...]
    obs: tuple[str, ...]
    seeds: tuple[int, ...]
    steps: int | None = None
    minutes: float | None = None
    preset: str | None = None
    set: tuple[str, ...] = ()
    test_episodes: int | None = None
    per_algorithm: tuple = ()  # ((algorithm, preset or None, set), ...)
    variants: tuple = ()  # ((name, set), ...) in the file's order; () runs each cell once, as it is
    seeds_in_one_program: bool = False
    source: str = "<spec>"

    def cells(self) -> list[Cell]:
        """Algorithm-major, then variant, corridor, observation mode and seed: the seeds of one
        table row run one after another."""
        variants = [v for v, _ in self.variants] or [""]
        return [Cell(a, s, o, k, v) for a, v, s, o, k in
                itertools.product(self.algorithms, variants, self.scenes, self.obs, self.seeds)]

    def rows(self) -> list[list[Cell]]:
        """The cells of each table row (its seeds), in the grid's order."""
        groups: dict = {}
        for cell in self.cells():
            groups.setdefault(cell.group, []).append(cell)
        return list(groups.values())

    def row_of(self, cell: Cell) -> list[Cell]:
        """The cells of `cell`'s row, itself among them."""
        return next(row for row in self.rows() if row[0].group == cell.group)

    def run_dir(self, cell: Cell, out) -> pathlib.Path:
        """Where `cell` trains under the experiment's folder `out`: `<cell name>/`, or with
        seeds_in_one_program `<row name>/s<seed>/`, where `train.py --seeds` writes each seed."""
        out = pathlib.Path(out)
        return out / cell.row_name / f"s{cell.seed}" if self.seeds_in_one_program else out / cell.name

    def _variant(self, cell: Cell) -> tuple[str, ...]:
        return next((sets for v, sets in self.variants if v == cell.variant), ())

    def _own(self, algorithm: str) -> tuple[str | None, tuple[str, ...]]:
        for a, preset, sets in self.per_algorithm:
            if a == algorithm:
                return preset, sets
        return None, ()

    def train_args(self, cell: Cell, out: pathlib.Path) -> list[str]:
        """`train.py`'s arguments for `cell`, writing into `out`."""
        algo, arch = ALGORITHMS[cell.algorithm]
        own_preset, own_set = self._own(cell.algorithm)
        preset = own_preset or self.preset
        args = ["--scene", cell.scene, "--obs", cell.obs, "--agent", arch, "--seed", str(cell.seed)]
        args += ["--preset", preset] if preset else []
        args += ["--steps", str(self.steps)] if self.steps is not None else []
        args += ["--minutes", f"{self.minutes:g}"] if self.minutes is not None else []
        for s in (f"algo={algo}", *self.set, *own_set, *self._variant(cell)):
            args += ["--set", s]
        return args + ["--out", str(out), "--no-progress"]

    def row_args(self, cells: list[Cell], out: pathlib.Path) -> list[str]:
        """`train.py`'s arguments for the seeds of one row (`cells`) in one program (`--seeds`),
        their runs in `out`/s<seed>."""
        args = self.train_args(cells[0], out)
        at = args.index("--seed")
        args[at:at + 2] = ["--seeds", *(str(c.seed) for c in cells)]
        return args

    def test_args(self, out: pathlib.Path) -> list[str]:
        """`eval.py`'s arguments for the test flights of the run trained into `out`: the
        paper's protocol (6.2) from its best checkpoint, into `out`/test."""
        return [str(out), "--episodes", str(self.test_episodes), "--no-gif", "--out", str(out / "test")]

    def config(self, cell: Cell, backend: str) -> C.TrainConfig:
        """The config `train.py` builds for `cell` on `backend` (its preset choice included)."""
        algo, arch = ALGORITHMS[cell.algorithm]
        own_preset, own_set = self._own(cell.algorithm)
        flags = dict(scene=config_name(scene_path(cell.scene)), seed=cell.seed, net={"arch": arch},
                     env={"obs": cell.obs})
        if self.steps is not None:
            flags["total_steps"] = self.steps
        sets = [f"algo={algo}", *self.set, *own_set, *self._variant(cell)]
        return C.resolve(backend, own_preset or self.preset, flags, sets)[1]


def _fail(source: str, field: str, value, why: str):
    raise ExperimentError(f"{source}: {field} = {value!r}: {why}")


def _list(d: dict, source: str, field: str, kind, allowed=None) -> tuple:
    v = d.get(field)
    if not isinstance(v, list) or not v:
        _fail(source, field, v, f"expected a non-empty list of {kind.__name__}s")
    for x in v:
        if not isinstance(x, kind) or isinstance(x, bool):
            _fail(source, field, x, f"expected a {kind.__name__}")
        if allowed is not None and x not in allowed:
            _fail(source, field, x, f"expected one of {', '.join(allowed)}")
    if len(set(v)) != len(v):
        _fail(source, field, v, "lists a value twice")
    return tuple(v)


def _sets(v, source: str, field: str) -> tuple[str, ...]:
    if not isinstance(v, list) or not all(isinstance(s, str) and "=" in s for s in v):
        _fail(source, field, v, "expected a list of 'PATH=VALUE' strings, as train.py --set takes")
    for s in v:
        path = s.partition("=")[0].strip()
        if path in _OWNED:
            _fail(source, field, s, f"{path} is the grid's own: set it with the spec's {_OWNED[path]}")
    return tuple(v)


def _tables(d: dict, source: str, field: str) -> dict:
    """The spec's [field.NAME] tables ({} without any)."""
    tables = d.get(field, {})
    if not isinstance(tables, dict):
        _fail(source, field, tables, f"expected tables [{field}.NAME]")
    return tables


def parse(d: dict, source: str = "<spec>", backend: str = "cpu") -> Spec:
    """A Spec from the TOML's table; ExperimentError naming `source`, the field and the value.
    Every cell's config is built for `backend`, so any field a run would refuse is refused now."""
    for k in d:
        if k not in _KEYS:
            _fail(source, k, d[k], f"unknown field; known: {', '.join(_KEYS)}")
    name = d.get("name")
    if not isinstance(name, str) or not name or "/" in name:
        _fail(source, "name", name, "expected a folder name (a non-empty string without '/')")
    algorithms = _list(d, source, "algorithms", str, tuple(ALGORITHMS))
    scenes = _list(d, source, "scenes", str)
    for s in scenes:
        try:
            if not scene_path(s).exists():
                _fail(source, "scenes", s, f"no such scene file ({scene_path(s)})")
        except SceneError as e:
            _fail(source, "scenes", s, str(e))
    names = {}
    for s in scenes:
        stem = pathlib.Path(s).stem
        if stem in names:
            _fail(source, "scenes", s, f"names the run directories as {names[stem]!r} does ({stem})")
        names[stem] = s
    obs = _list(d, source, "obs", str, OBS)
    seeds = _list(d, source, "seeds", int)
    steps, minutes, preset = d.get("steps"), d.get("minutes"), d.get("preset")
    if steps is not None and (not isinstance(steps, int) or isinstance(steps, bool) or steps < 1):
        _fail(source, "steps", steps, "expected a whole number of env steps >= 1")
    if minutes is not None and (not isinstance(minutes, (int, float)) or isinstance(minutes, bool) or not minutes > 0):
        _fail(source, "minutes", minutes, "expected a number of minutes > 0")
    if preset is not None and preset not in C.PRESETS:
        _fail(source, "preset", preset, f"expected one of {', '.join(C.PRESETS)}")
    sets = _sets(d.get("set", []), source, "set")
    tests = d.get("test_episodes")
    if tests is not None and (not isinstance(tests, int) or isinstance(tests, bool) or tests < 1):
        _fail(source, "test_episodes", tests, "expected a whole number of episodes >= 1")
    together = d.get("seeds_in_one_program", False)
    if not isinstance(together, bool):
        _fail(source, "seeds_in_one_program", together, "expected true or false")
    per = []
    for a, t in _tables(d, source, "algorithm").items():
        where = f"algorithm.{a}"
        if a not in algorithms:
            _fail(source, where, t, f"is not one of this spec's algorithms ({', '.join(algorithms)})")
        if not isinstance(t, dict) or set(t) - {"preset", "set"}:
            _fail(source, where, t, "expected a table of 'preset' and 'set' only")
        p = t.get("preset")
        if p is not None and p not in C.PRESETS:
            _fail(source, where + ".preset", p, f"expected one of {', '.join(C.PRESETS)}")
        per.append((a, p, _sets(t.get("set", []), source, where + ".set")))
    variants = []
    for v, t in _tables(d, source, "variant").items():
        where = f"variant.{v}"
        if not re.fullmatch(r"[a-z0-9_]+", v):
            _fail(source, where, t, "a variant's name names its run directories: lower-case letters, digits and '_'")
        if not isinstance(t, dict) or set(t) != {"set"}:
            _fail(source, where, t, "expected a table of 'set' only")
        variants.append((v, _sets(t["set"], source, where + ".set")))
    spec = Spec(name=name, algorithms=algorithms, scenes=scenes, obs=obs, seeds=seeds, steps=steps,
                minutes=None if minutes is None else float(minutes), preset=preset, set=sets, test_episodes=tests,
                per_algorithm=tuple(per), variants=tuple(variants), seeds_in_one_program=together, source=source)
    for cell in spec.cells():
        try:
            C.check_chunks(spec.config(cell, backend))
        except ConfigError as e:
            raise ExperimentError(f"{source}: run {cell.name}: {'; '.join(e.problems)}") from None
        except ValueError as e:
            raise ExperimentError(f"{source}: run {cell.name}: {e}") from None
    return spec


def load(path, backend: str = "cpu") -> Spec:
    """The spec in the TOML file `path` (`parse`)."""
    path = pathlib.Path(path)
    try:
        d = tomllib.loads(path.read_text())
    except OSError as e:
        raise ExperimentError(f"{path}: cannot read: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ExperimentError(f"{path}: not valid TOML: {e}") from None
    return parse(d, str(path), backend)
