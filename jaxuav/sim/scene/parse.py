"""Scene files: TOML text -> validated `Scene` (`loads`, `load`, `load_with_text`), finding
a file by name or path (`scene_path`, `SCENES_DIR`) and a suite of them (`suite_path`,
`suite_scenes`, `suites`), the folders for evaluation only (`EVALUATION_ONLY`,
`check_trainable`), and the checks `_validate` makes that a drone sphere can fly the
corridor: its start, every obstacle's opening, and a path from the start to the goal past
all of them (`path.closed_section`)."""

from __future__ import annotations

import math
import pathlib
import re
import tomllib

import jax.numpy as jnp
import numpy as np

from jaxuav.sim import geometry as G
from jaxuav.sim.scene.layout import EXPAND, host, on_host, prim_aabb
from jaxuav.sim.scene.path import NO_PATH, closed_section
from jaxuav.sim.scene.pool import longest, max_y_extent
from jaxuav.sim.scene.schema import (
    CORRIDOR_FIELDS,
    DEFAULT_DRONE_RADIUS,
    OBSTACLE_FIELDS,
    POOL_ORDERS,
    Corridor,
    FieldSpec,
    Obstacle,
    Pool,
    Scene,
    SceneError,
)


# ----------------------------------------------------------------------------- parsing


def _where(path, obstacle=None, field=None) -> str:
    """`path: obstacle[i] (kind): field 'f'`; `obstacle` is (index, kind), or a table's name."""
    s = str(path)
    if isinstance(obstacle, str):
        s += f": {obstacle}"
    elif obstacle is not None:
        s += f": obstacle[{obstacle[0]}] ({obstacle[1]})"
    if field is not None:
        s += f": field '{field}'"
    return s


FLOAT32_MAX = float(np.finfo(np.float32).max)


def _number(path, where_o, name, value, what="a number") -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SceneError(f"{_where(path, where_o, name)}: expected {what}, got {value!r}")
    try:
        finite = math.isfinite(value)
    except OverflowError:  # an integer beyond any float
        raise SceneError(f"{_where(path, where_o, name)}: expected a finite number, got an integer of "
                         f"{len(str(abs(value)))} digits") from None
    if not finite:
        raise SceneError(f"{_where(path, where_o, name)}: expected a finite number, got {value!r}")
    if abs(value) > FLOAT32_MAX:
        # The world is float32: past its range a value becomes inf, and the checks then see NaN.
        raise SceneError(f"{_where(path, where_o, name)}: {float(value):g} is past float32 range "
                         f"(at most {FLOAT32_MAX:.4g} in magnitude)")
    return float(value)


def _range_or_number(path, where_o, name, value, allow_range) -> tuple[float, float]:
    if isinstance(value, dict):
        if not allow_range:
            raise SceneError(
                f"{_where(path, where_o, name)}: ranges are allowed only in obstacle fields, got {value!r}"
            )
        if set(value) != {"uniform"}:
            raise SceneError(
                f"{_where(path, where_o, name)}: expected a number or {{ uniform = [lo, hi] }}, got {value!r}"
            )
        r = value["uniform"]
        if not isinstance(r, list) or len(r) != 2:
            raise SceneError(f"{_where(path, where_o, name)}: uniform needs [lo, hi], got {r!r}")
        lo = _number(path, where_o, name, r[0])
        hi = _number(path, where_o, name, r[1])
        if lo > hi:
            raise SceneError(f"{_where(path, where_o, name)}: uniform range has lo > hi: [{lo}, {hi}]")
        return lo, hi
    v = _number(path, where_o, name, value)
    return v, v


def _parse_field(path, where_o, name, spec: FieldSpec, value, allow_range) -> tuple[np.ndarray, np.ndarray]:
    if spec.dim == 0:
        lo, hi = _range_or_number(path, where_o, name, value, allow_range)
        lo, hi = np.array(lo), np.array(hi)
    else:
        if isinstance(value, dict) and allow_range and set(value) == {"uniform"}:
            r = value["uniform"]
            ok = (
                isinstance(r, list) and len(r) == 2
                and all(isinstance(x, list) and len(x) == spec.dim for x in r)
            )
            if not ok:
                raise SceneError(
                    f"{_where(path, where_o, name)}: vector uniform needs [[lo x{spec.dim}], [hi x{spec.dim}]], got {r!r}"
                )
            lo = np.array([_number(path, where_o, name, x) for x in r[0]])
            hi = np.array([_number(path, where_o, name, x) for x in r[1]])
            if np.any(lo > hi):
                raise SceneError(f"{_where(path, where_o, name)}: uniform range has lo > hi: {r!r}")
        elif isinstance(value, (list, tuple)) and len(value) == spec.dim:
            pairs = [_range_or_number(path, where_o, name, x, allow_range) for x in value]
            lo = np.array([p[0] for p in pairs])
            hi = np.array([p[1] for p in pairs])
        else:
            raise SceneError(
                f"{_where(path, where_o, name)}: expected a list of {spec.dim} numbers, got {value!r}"
            )
    if spec.positive and np.any(lo <= 0):
        raise SceneError(f"{_where(path, where_o, name)}: must be > 0, got {value!r}")
    if spec.nonneg and np.any(lo < 0):
        raise SceneError(f"{_where(path, where_o, name)}: must be >= 0, got {value!r}")
    return lo, hi


def _parse_table(path, where_o, table: dict, specs: dict, allow_range: bool, skip=()) -> tuple[dict, dict]:
    extra = sorted(set(table) - set(specs) - set(skip))
    if extra:
        raise SceneError(
            f"{_where(path, where_o, extra[0])}: unknown field (allowed: {', '.join(specs)})"
        )
    lo, hi = {}, {}
    for name, spec in specs.items():
        if name in table:
            lo[name], hi[name] = _parse_field(path, where_o, name, spec, table[name], allow_range)
        elif spec.default is not None:
            lo[name] = hi[name] = np.array(spec.default, dtype=float)
        else:
            raise SceneError(f"{_where(path, where_o, name)}: missing required field")
    return lo, hi


def loads(text: str, path: str = "<string>", *, drone_radius: float | None = None,
          default_name: str | None = None) -> Scene:
    """Parse and validate scene TOML text (see `load`). `path` names the text in errors and
    `Scene.path`; the scene's name, unless the text gives one, is `default_name` or the
    stem of `path`, made a file name (`name_from_file`)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{path}: TOML syntax error: {e}") from None
    known = {"name", "description", "corridor", "obstacle", "pool"}
    for k in data:
        if k not in known:
            raise SceneError(f"{path}: unknown top-level key '{k}' (allowed: {', '.join(sorted(known))})")
    if "corridor" not in data or not isinstance(data["corridor"], dict):
        raise SceneError(f"{path}: missing [corridor] table")
    clo, _ = _parse_table(path, "[corridor]", data["corridor"], CORRIDOR_FIELDS, allow_range=False)
    corridor = Corridor(
        length=float(clo["length"]), width=float(clo["width"]), height=float(clo["height"]),
        goal_y=float(clo["goal_y"]), start=tuple(float(v) for v in clo["start"]),
        start_jitter=tuple(float(v) for v in clo["start_jitter"]), back_y=float(clo["back_y"]),
    )
    raw_obs = data.get("obstacle", [])
    if not isinstance(raw_obs, list):
        raise SceneError(f"{path}: 'obstacle' must be an array of tables ([[obstacle]])")
    pooled = "pool" in data
    obstacles, weights = [], []
    for i, t in enumerate(raw_obs):
        if not isinstance(t, dict):
            raise SceneError(f"{path}: obstacle[{i}]: expected a table, got {t!r}")
        kind = t.get("kind")
        if not isinstance(kind, str) or kind not in OBSTACLE_FIELDS:
            raise SceneError(
                f"{path}: obstacle[{i}] ({kind}): field 'kind': unknown kind {kind!r} "
                f"(known: {', '.join(OBSTACLE_FIELDS)})"
            )
        specs = OBSTACLE_FIELDS[kind]
        if pooled:
            # The pool sets where each obstacle stands along y; a `y` of its own would move nothing.
            if "y" in t:
                raise SceneError(f"{_where(path, (i, kind), 'y')}: a pool's obstacle is placed along y by the "
                                 f"pool's first_y and gap; leave y out")
            specs = {k: (FieldSpec(default=0.0) if k == "y" else v) for k, v in specs.items()}
            w = _number(path, (i, kind), "weight", t.get("weight", 1.0))
            if w <= 0:
                raise SceneError(f"{_where(path, (i, kind), 'weight')}: must be > 0, got {w:g}")
            weights.append(w)
        elif "weight" in t:
            raise SceneError(f"{_where(path, (i, kind), 'weight')}: a weight is the obstacle's chance in a [pool] "
                             f"draw, and this scene has no [pool] table")
        lo, hi = _parse_table(path, (i, kind), t, specs, True, skip=("kind", "weight") if pooled else ("kind",))
        obstacles.append(Obstacle(i, kind, lo, hi))
    pool = _parse_pool(path, data["pool"], tuple(weights)) if pooled else None
    if "name" in data:
        name = data["name"]
        if not isinstance(name, str) or not re.fullmatch(NAME, name):
            # It names the scene's figures and rows in eval.py's output, so it must be a file name.
            raise SceneError(f"{path}: field 'name': expected a non-empty name of letters, digits, '_', '-' or '.', "
                             f"got {name!r}")
    else:
        stem = default_name or pathlib.Path(path).stem
        name = name_from_file(stem)
        if name is None:
            raise SceneError(f"{path}: no field 'name', and the file name {stem!r} gives none (it holds no letter "
                             f"or digit); add name = \"...\" of letters, digits, '_', '-' or '.'")
    scene = Scene(path=str(path), name=name, corridor=corridor, obstacles=tuple(obstacles),
                  checked_radius=DEFAULT_DRONE_RADIUS if drone_radius is None else float(drone_radius), pool=pool)
    with on_host():
        _validate(scene, scene.checked_radius)
    return scene


POOL_FIELDS = ("count", "first_y", "gap", "order")


def _parse_pool(path, table, weights: tuple) -> Pool:
    """The [pool] table: count (an integer or [lo, hi] of integers, inclusive), first_y and gap
    (a number or { uniform = [lo, hi] }), order ('shuffle', the default, or 'file')."""
    where = "[pool]"
    if not isinstance(table, dict):
        raise SceneError(f"{path}: 'pool' must be a table ([pool])")
    extra = sorted(set(table) - set(POOL_FIELDS))
    if extra:
        raise SceneError(f"{_where(path, where, extra[0])}: unknown field (allowed: {', '.join(POOL_FIELDS)})")
    for name in ("count", "first_y", "gap"):
        if name not in table:
            raise SceneError(f"{_where(path, where, name)}: missing required field")
    count = table["count"]
    ends = count if isinstance(count, list) and len(count) == 2 else [count, count]
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in ends):
        raise SceneError(f"{_where(path, where, 'count')}: expected an integer or [lo, hi] of integers, got {count!r}")
    lo, hi = ends
    n = len(weights)
    if not 0 <= lo <= hi or hi < 1 or hi > n:
        raise SceneError(f"{_where(path, where, 'count')}: {count!r} is not a range 0 <= lo <= hi, 1 <= hi <= {n}, "
                         f"the pool's {n} obstacles")
    first_y = _range_or_number(path, where, "first_y", table["first_y"], True)
    gap = _range_or_number(path, where, "gap", table["gap"], True)
    if gap[0] < 0:
        raise SceneError(f"{_where(path, where, 'gap')}: must be >= 0, got {table['gap']!r}")
    order = table.get("order", "shuffle")
    if order not in POOL_ORDERS:
        raise SceneError(f"{_where(path, where, 'order')}: expected one of {', '.join(map(repr, POOL_ORDERS))}, "
                         f"got {order!r}")
    return Pool(count=(lo, hi), first_y=first_y, gap=gap, order=order, weights=weights)


NAME = r"[A-Za-z0-9][A-Za-z0-9_.-]*"


def name_from_file(stem: str) -> str | None:
    """The name of a scene whose file gives none, from its file name: each run of characters
    a file name in eval.py's output cannot hold becomes '_' ('my scene' -> 'my_scene'), so a
    file named as users name files loads; None when no letter or digit is left."""
    name = re.sub(r"^[^A-Za-z0-9]+", "", re.sub(r"[^A-Za-z0-9_.-]+", "_", stem))
    return name if re.fullmatch(NAME, name) else None


def read_text(path) -> str:
    """A scene file's text, or SceneError naming the file."""
    p = pathlib.Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except OSError as e:
        raise SceneError(f"{p}: cannot read scene file: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise SceneError(f"{p}: not a TOML text file (not UTF-8 at byte {e.start})") from None


def load(path, *, drone_radius: float | None = None) -> Scene:
    """Read a scene file (a path, or a name or path as `scene_path` finds it, so that
    `load_world("scenes/env1.toml")` works from any directory). Raises SceneError (file,
    obstacle index and kind, field) on bad input, including an opening or a start a drone
    sphere of `drone_radius` (default DEFAULT_DRONE_RADIUS) cannot clear."""
    return load_with_text(path, drone_radius=drone_radius)[0]


def load_with_text(path, *, drone_radius: float | None = None) -> tuple[Scene, str]:
    """`load`, with the file's text: what a run or an evaluation keeps of its scene."""
    p = scene_path(path)
    text = read_text(p)
    return loads(text, str(p), drone_radius=drone_radius), text


# The repository's scenes/: this file is jaxuav/sim/scene/parse.py.
SCENES_DIR = pathlib.Path(__file__).resolve().parents[3] / "scenes"


def config_name(path) -> str:
    """How a run's config.json names the scene at `path`: from the repository's root for a
    bundled one (found from any directory, `scene_path`), else as an absolute path."""
    p = pathlib.Path(path).resolve()
    try:
        return str(p.relative_to(SCENES_DIR.parent))
    except ValueError:
        return str(p)


def scene_path(name_or_path) -> pathlib.Path:
    """A scene file by path (`.toml` may be left off), or by bare name ('env1') from the
    repository's scenes/.

    A relative path that is not found from the working directory is looked up from the
    repository's root as well, so that the default `scenes/env1.toml` (and a checkpoint's
    config that names it) works from any directory."""
    if not str(name_or_path).strip():
        raise SceneError(f"scene {str(name_or_path)!r}: empty name (expected a .toml path or a name such as 'env1')")
    p = pathlib.Path(name_or_path)
    if p.suffix != ".toml" and len(p.parts) == 1 and not p.exists():
        return SCENES_DIR / f"{p}.toml"
    for q in (p,) if p.suffix == ".toml" else (p, p.with_name(p.name + ".toml")):
        if q.exists():
            return q
        if not q.is_absolute() and (SCENES_DIR.parent / q).exists():
            return SCENES_DIR.parent / q
    return p  # not found: the error names the path as given


# Folders of scenes for evaluation only (the held-out suite: its README.md says why).
# Training refuses their files (`check_trainable`); evaluation flies them by path or suite.
EVALUATION_ONLY = (SCENES_DIR / "heldout",)


def evaluation_only(path) -> pathlib.Path | None:
    """The EVALUATION_ONLY folder that holds the scene file `path` (found as `scene_path`
    finds it), or None."""
    p = scene_path(path).resolve()
    return next((d for d in EVALUATION_ONLY if p.is_relative_to(d.resolve())), None)


def check_trainable(path, what: str = "scene") -> None:
    """Refuse, in one line naming `what` and the file, a scene from a folder of scenes for
    evaluation only: a policy trained (or anything chosen) on it would make its figures
    measure memory, not generalisation."""
    folder = evaluation_only(path)
    if folder is not None:
        shown = folder.relative_to(SCENES_DIR.parent) if folder.is_relative_to(SCENES_DIR.parent) else folder
        raise SceneError(f"{what} = {str(path)!r}: a corridor of {shown}/, a suite for evaluation only (its "
                         f"README.md says why); train on scenes/*.toml or a family of scenes/families/")


def suites() -> list[str]:
    """The names of the suites in the repository's scenes/: its folders of .toml files."""
    if not SCENES_DIR.is_dir():
        return []
    return sorted(d.name for d in SCENES_DIR.iterdir() if d.is_dir() and any(d.glob("*.toml")))


def suite_path(name_or_path) -> pathlib.Path:
    """A suite of corridors, a folder of .toml scene files: by path (from the working
    directory, else from the repository's root, as `scene_path`), or by bare name from the
    repository's scenes/ ('heldout': scenes/heldout). Raises SceneError in one line naming
    what was asked and the suites there are."""
    p = pathlib.Path(name_or_path)
    tried = [p] if p.is_absolute() else [p, SCENES_DIR.parent / p]
    if len(p.parts) == 1 and not p.exists():
        tried.insert(0, SCENES_DIR / p)
    for d in tried:
        if d.is_dir():
            if not any(d.glob("*.toml")):
                raise SceneError(f"suite {str(name_or_path)!r}: {d} holds no .toml scene files")
            return d
    raise SceneError(f"suite {str(name_or_path)!r}: no such suite (a folder of .toml scene files, or one of "
                     f"{SCENES_DIR}'s: {', '.join(suites()) or 'none'})")


def suite_scenes(name_or_path) -> list[pathlib.Path]:
    """The scene files of a suite (`suite_path`), in file-name order; its subfolders are
    not part of it."""
    return sorted(suite_path(name_or_path).glob("*.toml"))


def entry_scenes(entry) -> tuple[bool, list[pathlib.Path]]:
    """An `eval_scenes` entry's scene files: (False, [the file]) for a scene file or a name in
    scenes/, (True, its files) for a suite. A missing suite raises SceneError naming the
    suites there are."""
    found = scene_path(entry)
    if found.is_file() or pathlib.Path(str(entry)).suffix == ".toml":
        return False, [found]
    return True, suite_scenes(entry)


# ----------------------------------------------------------------------------- validation


def _point_in_section(c: Corridor, x, z) -> bool:
    return -c.width / 2 - 1e-9 <= x <= c.width / 2 + 1e-9 and -1e-9 <= z <= c.height + 1e-9


def _opening_across(what: str, p: dict, W: float) -> list[tuple[str, str]]:
    """An opening `width` wide centred on `x` must fit inside the corridor's width W."""
    if p["width"] >= W:
        return [("width", f"{what} width {p['width']:g} is not smaller than the corridor width {W:g}")]
    if abs(p["x"]) + p["width"] / 2 > W / 2:
        return [("x", f"{what} centred at x = {p['x']:g} leaves the section")]
    return []


def _narrow(what: str, opening: float, r: float) -> str | None:
    """Why an opening `opening` m across stops the drone (a sphere of radius r), or None."""
    if opening < 2 * r:
        return f"{what} is {opening:.3g} m, too narrow for the drone ({2 * r:g} m across)"
    return None


def _section_clearance(c: Corridor, a, b, r: float, step: float = 0.05) -> float:
    """The largest clearance (m) from any point of the corridor's x-z section to both its
    walls and the 2-D stadium of radius r around segment a-b: the radius of the largest
    sphere that passes an inclined cylinder, on a `step` grid."""
    x, z = np.meshgrid(np.arange(-c.width / 2, c.width / 2 + 1e-9, step), np.arange(0.0, c.height + 1e-9, step))
    q = np.stack([x.ravel(), z.ravel()], -1)
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    t = np.clip(((q - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    to_cylinder = np.linalg.norm(q - (a + t[:, None] * ab), axis=-1) - r
    to_walls = np.minimum.reduce([q[:, 0] + c.width / 2, c.width / 2 - q[:, 0], q[:, 1], c.height - q[:, 1]])
    return float(np.max(np.minimum(to_cylinder, to_walls)))


def _check_kind(o: Obstacle, p: dict, c: Corridor, r: float) -> list[tuple[str, str]]:
    """Kind-specific geometric rules at one set of field values -> [(field, problem)]: the
    obstacle stays in the section and leaves an opening a drone of radius r fits through (free-form
    box, capsule and sphere are checked against the corridor and the start only)."""
    bad = []
    W, H = c.width, c.height
    k = o.kind
    if k == "cylinder":
        if abs(p["x"]) > W / 2:
            bad.append(("x", f"column centre x = {p['x']:g} is outside the corridor |x| <= {W / 2:g}"))
        elif 2 * p["radius"] >= W:
            bad.append(("radius", f"column of radius {p['radius']:g} blocks the {W:g} m wide corridor"))
        elif why := _narrow("the wider gap beside the column", W / 2 + abs(p["x"]) - p["radius"], r):
            bad.append(("radius", why))
    elif k == "inclined_cylinder":
        for f in ("0", "1"):
            if not _point_in_section(c, p["x" + f], p["z" + f]):
                bad.append(("x" + f, f"end point ({p['x' + f]:g}, {p['z' + f]:g}) is outside the section"))
        if not bad and np.allclose((p["x0"], p["z0"]), (p["x1"], p["z1"])):
            bad.append(("x1", f"both end points are ({p['x0']:g}, {p['z0']:g}): a bar needs two distinct ends"))
        free = _section_clearance(c, (p["x0"], p["z0"]), (p["x1"], p["z1"]), p["radius"])
        if not bad and (why := _narrow("the widest opening left beside the cylinder", 2 * free, r)):
            bad.append(("radius", why))
    elif k == "beam":
        if not 0 < p["z"] < H:
            bad.append(("z", f"beam height z = {p['z']:g} is outside (0, {H:g})"))
        elif p["thickness"] >= H:
            bad.append(("thickness", f"beam of thickness {p['thickness']:g} fills the {H:g} m high section"))
        elif why := _narrow("the larger gap above or below the beam",
                            max(p["z"] - p["thickness"] / 2, H - p["z"] - p["thickness"] / 2), r):
            bad.append(("z", why))
    elif k == "window":
        cx, cz = p["center"]
        w, h = p["size"]
        if w >= W or h >= H:
            bad.append(("size", f"opening {w:g} x {h:g} is not smaller than the section {W:g} x {H:g}"))
        elif not (-W / 2 <= cx - w / 2 and cx + w / 2 <= W / 2 and 0 <= cz - h / 2 and cz + h / 2 <= H):
            bad.append(("center", f"opening centred at ({cx:g}, {cz:g}) of {w:g} x {h:g} leaves the section"))
        elif why := _narrow("the window's smaller side", min(w, h), r):
            bad.append(("size", why))
    elif k == "s_curve":
        if p["gap"] >= W:
            bad.append(("gap", f"gap {p['gap']:g} is not smaller than the width {W:g}"))
        elif why := _narrow("the gap", p["gap"], r):
            bad.append(("gap", why))
        if p["length"] < 2 * p["thickness"]:
            bad.append(("length", f"length {p['length']:g} is shorter than two walls of {p['thickness']:g}"))
    elif k == "u_channel":
        bad += _opening_across("trough", p, W)
        if p["floor"] >= H:
            bad.append(("floor", f"trough floor {p['floor']:g} is not below the ceiling {H:g}"))
        elif why := _narrow("the trough's height above its floor", H - p["floor"], r):
            bad.append(("floor", why))
        if not bad and (why := _narrow("the trough's width", p["width"], r)):
            bad.append(("width", why))
    elif k == "arch":
        bad += _opening_across("arch", p, W)
        if p["height"] + p["width"] / 2 >= H:
            bad.append(("height", f"arch top {p['height'] + p['width'] / 2:g} reaches the ceiling {H:g}"))
        if not bad and (why := _narrow("the arch's width", p["width"], r)):
            bad.append(("width", why))
    elif k == "capsule":
        if np.allclose(p["from"], p["to"]):
            bad.append(("to", f"'from' and 'to' are the same point {list(p['from'])}: a sphere is the kind for that"))
    return bad


def _validate(scene: Scene, r: float | None = None) -> None:
    """Refuse a scene whose corridor, start or obstacles (at nominal values and both ends of
    their ranges) a drone sphere of radius r (default DEFAULT_DRONE_RADIUS) cannot fly."""
    r = DEFAULT_DRONE_RADIUS if r is None else r
    path, c = scene.path, scene.corridor
    if c.goal_y > c.length:
        raise SceneError(f"{path}: [corridor]: field 'goal_y': goal {c.goal_y:g} is beyond the length {c.length:g}")
    if c.back_y >= 0 or c.back_y >= c.start[1]:
        raise SceneError(f"{path}: [corridor]: field 'back_y': back wall {c.back_y:g} must lie behind the start")
    sx, sy, sz = c.start
    jx, jy, jz = c.start_jitter
    if not (abs(sx) + jx < c.width / 2 and 0 < sz - jz and sz + jz < c.height and c.back_y < sy - jy < c.goal_y):
        raise SceneError(
            f"{path}: [corridor]: field 'start': start {list(c.start)} with jitter {list(c.start_jitter)} "
            f"is not inside the corridor (|x| < {c.width / 2:g}, 0 < z < {c.height:g}, {c.back_y:g} < y < goal)"
        )
    if sy + jy >= c.goal_y:
        # A start drawn past the goal plane would count as a success before any flight.
        raise SceneError(
            f"{path}: [corridor]: field 'start_jitter': start y {sy:g} + jitter {jy:g} reaches the goal at "
            f"y {c.goal_y:g}; every start must lie before the goal"
        )
    # Check every obstacle at its nominal value and at the low and high ends of its ranges.
    # Its primitives are taken to the host once: outside a trace every jnp operation is
    # dispatched alone, tens of seconds over the primitives of 500 obstacles.
    laid = {"": [], " (at the low end of its ranges)": [], " (at the high end of its ranges)": []}
    for o in scene.obstacles:
        where_o = (o.index, o.kind)
        for label, vals in zip(laid, (o.nominal(), o.lo, o.hi)):
            if label and not o.is_random:  # its ends are its nominal value, checked already
                laid[label].append(laid[""][-1])
                continue
            pv = {k: (v.tolist() if v.ndim else float(v)) for k, v in vals.items()}
            for field, why in _check_kind(o, pv, c, r):
                raise SceneError(f"{_where(path, where_o, field)}: {why}{label}")
            sub = [host(q) for q in EXPAND[o.kind]({k: jnp.asarray(v) for k, v in vals.items()}, c)]
            laid[label].append(sub)
            lo = np.min([prim_aabb(q, np)[0] for q in sub], axis=0)
            hi = np.max([prim_aabb(q, np)[1] for q in sub], axis=0)
            # A pool's obstacle stands where the pool puts it: its y is checked with the pool's.
            inside = (
                hi[0] > -c.width / 2 and lo[0] < c.width / 2 and hi[2] > 0 and lo[2] < c.height
                and (scene.pool is not None or lo[1] >= c.back_y and hi[1] <= c.length)
            )
            if not inside:
                field = "y" if "y" in vals else ("pos" if "pos" in vals else "from")
                raise SceneError(
                    f"{_where(path, where_o, field)}: obstacle spans x [{lo[0]:.3g}, {hi[0]:.3g}], "
                    f"y [{lo[1]:.3g}, {hi[1]:.3g}], z [{lo[2]:.3g}, {hi[2]:.3g}], outside the corridor "
                    f"(x within +-{c.width / 2:g}, y in [{c.back_y:g}, {c.length:g}], z in [0, {c.height:g}]){label}"
                )
    if scene.pool is not None:
        _validate_pool(scene, r)
        return
    # The start (and the corners of its jitter box) must be clear of every obstacle; for a
    # family, `compile` checks sampled layouts too.
    corners = _start_corners(c)
    for o, sub in zip(scene.obstacles, laid[""]):
        if min(np.min(G.geom_sdf(q.type, q.pos, q.quat, q.size, corners, xp=np)) for q in sub) < r:
            raise SceneError(
                f"{_where(path, (o.index, o.kind), 'y' if 'y' in o.lo else 'pos')}: the start "
                f"{list(c.start)} (jitter {list(c.start_jitter)}) lies inside or within the drone's "
                f"radius {r:g} m of this obstacle"
            )
    # Obstacles that each leave an opening can close the corridor together. A family's
    # layouts with every range at one end are checked here, drawn ones by `compile`.
    for (label, prims), end in zip(laid.items(), ("", " (every range at its low end)", " (every range at its high end)")):
        if (not end or scene.is_family) and (why := closed_section(c, scene.obstacles, prims, r)):
            raise SceneError(f"{path}: {NO_PATH} for the drone's radius {r:g} m: {why}{end}")


def _validate_pool(scene: Scene, r: float) -> None:
    """Refuse a pool whose first obstacle can reach the start box, or whose longest draw ends
    past the goal. Every obstacle lies at or past the first one's near edge, so one clear of
    the start by r clears them all; `compile` checks drawn layouts for a path."""
    path, c, pool = scene.path, scene.corridor, scene.pool
    start_end = c.start[1] + c.start_jitter[1]
    if pool.first_y[0] < start_end + r:
        raise SceneError(f"{_where(path, '[pool]', 'first_y')}: the first obstacle's near edge may lie at y "
                         f"{pool.first_y[0]:g}, less than the drone's radius {r:g} m past the start box (which "
                         f"ends at y {start_end:g}); every draw must start at y >= {start_end + r:g}")
    extents = [max_y_extent(o, c) for o in scene.obstacles]
    far = longest(pool, extents)
    if far > c.goal_y:
        n = pool.count[1]
        raise SceneError(f"{_where(path, '[pool]', 'count')}: the longest draw ends at y {far:.3g}, past the goal at "
                         f"y {c.goal_y:g} (first_y up to {pool.first_y[1]:g}, then the {n} longest obstacles, "
                         f"{sum(sorted(extents, reverse=True)[:n]):.3g} m in all, and {max(n - 1, 0)} gaps of up to "
                         f"{pool.gap[1]:g} m); lower count, first_y or gap, or lengthen the corridor")


def _start_corners(c: Corridor) -> np.ndarray:
    """The start and the corners and edge midpoints of its jitter box, [27, 3]."""
    return np.array(c.start) + np.array(c.start_jitter) * np.array(
        [[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], dtype=float
    )
