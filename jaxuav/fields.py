"""Config fields: one-line docs, static and dynamic marks, checked building from JSON.

Every config section is a frozen dataclass owned by the module that uses it (`EnvConfig` in
`envs/corridor.py`, `SACConfig` in `agents/sac.py`, ...); the run's tree is assembled in
`training/config.py`. Each field is declared once, with `static` or `dynamic`:

    static   its value shapes arrays or picks code paths of a jitted program (sizes, modes,
             flags): changing it compiles a new program
    dynamic  a rate, gain or coefficient that the program reads as a number: a sweep could
             vmap it without recompiling

A field that picks a code path (a null that switches a term off, a threshold tested in
Python) is static, and so are the host loop's own fields (steps, seed, the evaluation and
checkpoint schedule): no jitted program takes them as an input.

and a one-line doc, which `python train.py --help` prints beside the field's type and default.

A section may define `problems(self) -> list[str]`, each "field = value: expected ...";
`check` raises them as one `ConfigError` (from `__post_init__`), and `build` prefixes them
with the section's path in the tree (`env.max_steps = 0: expected >= 1`).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import typing
from typing import Any

STATIC = "static"
DYNAMIC = "dynamic"


class ConfigError(ValueError):
    """A config value is unknown, of the wrong type or out of range; names the field."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("bad config: " + "; ".join(self.problems))


def static(default=dataclasses.MISSING, doc: str = "", *, factory=None):
    """A field that shapes the program (see the module docstring)."""
    return _field(default, doc, STATIC, factory)


def dynamic(default=dataclasses.MISSING, doc: str = "", *, factory=None):
    """A field the program reads as a number (see the module docstring)."""
    return _field(default, doc, DYNAMIC, factory)


def section(cls, doc: str = ""):
    """A nested section, built from its own defaults."""
    return dataclasses.field(default_factory=cls, metadata={"doc": doc, "kind": "section"})


def _field(default, doc, kind, factory):
    meta = {"doc": doc, "kind": kind}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def check(obj) -> None:
    """Raise the section's `problems()` as one ConfigError (call from `__post_init__`)."""
    problems = obj.problems() if hasattr(obj, "problems") else []
    if problems:
        raise ConfigError(problems)


def is_section(f: dataclasses.Field) -> bool:
    return f.metadata.get("kind") == "section"


def section_type(cls, f: dataclasses.Field):
    return typing.get_type_hints(cls)[f.name]


# ----------------------------------------------------------------------------- values


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return (_is_int(v) or isinstance(v, float)) and math.isfinite(v)


_KINDS = {  # annotation -> (accepts, what the error says it expected)
    "int": (_is_int, "an integer"),
    "float": (_is_number, "a finite number"),
    "bool": (lambda x: isinstance(x, bool), "true or false"),
    "str": (lambda x: isinstance(x, str), "a string"),
}


def _annotation(cls, f: dataclasses.Field) -> str:
    return f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))


def _value(name: str, type_: str, v):
    """A JSON value against its annotation: 'int', 'float', 'bool', 'str', 'tuple[T, ...]',
    'tuple[T, T]' and 'X | None', so that `--set sac.batch_size=abc` or a hand-edited
    config.json is refused by name, not by a comparison deep in validation."""
    if type_.endswith(" | None"):
        if v is None:
            return None
        type_ = type_[: -len(" | None")]
    if type_.startswith("tuple["):
        items = [t.strip() for t in type_[len("tuple["):-1].split(",")]
        if items == ["str", "..."] and isinstance(v, str):
            v = [v]  # `--set eval_scenes=heldout`: a name where a list of names goes is a list of one
        if not isinstance(v, (list, tuple)):
            raise ConfigError([f"{name} = {v!r}: expected a list"])
        if items[-1] != "...":
            if len(v) != len(items):
                raise ConfigError([f"{name} = {json.dumps(list(v))}: expected {len(items)} values"])
        else:
            items = [items[0]] * len(v)
        return tuple(_value(f"{name}[{i}]", t, x) for i, (t, x) in enumerate(zip(items, v)))
    if type_ == "float" and _is_int(v):
        return float(v)  # `--set env.rewards.r2_progress=1` parses as an int
    accepts, expected = _KINDS.get(type_, (lambda x: True, ""))
    if not accepts(v):
        raise ConfigError([f"{name} = {v!r}: expected {expected}"])
    return v


# ----------------------------------------------------------------------------- tree


def paths(cls, prefix: str = "") -> list[str]:
    """Every field's dotted path in a section tree."""
    return [row[0] for row in describe(cls, prefix)]


def suggest(name: str, known: list[str], n: int = 3) -> str:
    """' (did you mean a, b?)' for the known paths nearest `name`, by the whole path and by
    its last part (`spread_starts` finds `env.spread_starts`)."""
    leaf = name.rsplit(".", 1)[-1]
    same_leaf = [k for k in known if k.rsplit(".", 1)[-1] == leaf]
    close = difflib.get_close_matches(name, known, n=n, cutoff=0.6)
    by_leaf = difflib.get_close_matches(leaf, [k.rsplit(".", 1)[-1] for k in known], n=n, cutoff=0.75)
    leafy = [k for k in known if k.rsplit(".", 1)[-1] in by_leaf]
    picks = list(dict.fromkeys(same_leaf + close + leafy))[:n]
    return f" (did you mean {', '.join(picks)}?)" if picks else ""


def build(cls, values: dict, where: str = ""):
    """A section from a JSON-like dict: unknown fields refused with the nearest names, each
    value checked against its annotation, nested sections built in turn, and every problem
    named by its path in the tree."""
    if not isinstance(values, dict):
        raise ConfigError([f"{where.rstrip('.') or 'config'} = {values!r}: expected a table of fields"])
    known = {f.name: f for f in dataclasses.fields(cls)}
    kw, problems = {}, []
    for k, v in values.items():
        if k not in known:
            problems.append(f"unknown field {where}{k!r}{suggest(k, list(known))}")
            continue
        f = known[k]
        try:
            kw[k] = (build(section_type(cls, f), v, f"{where}{k}.") if is_section(f)
                     else _value(f"{where}{k}", _annotation(cls, f), v))
        except ConfigError as e:
            problems += e.problems
    if problems:
        raise ConfigError(problems)
    try:
        obj = cls(**kw)
        if "__post_init__" not in vars(cls):
            check(obj)  # a pytree section checks here: its __post_init__ would see tracers
    except ConfigError as e:
        raise ConfigError([where + p for p in e.problems]) from None
    return obj


def to_dict(obj) -> dict:
    """The section as JSON-ready nested dicts (tuples as lists)."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        out[f.name] = to_dict(v) if is_section(f) else (list(v) if isinstance(v, tuple) else v)
    return out


def merge(a: dict, b: dict) -> dict:
    """`b` over `a`, section by section: a partial section in `b` keeps `a`'s other fields."""
    out = dict(a)
    for k, v in b.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def set_path(d: dict, path: str, value: Any, known: list[str]) -> dict:
    """`d` with the field at dotted `path` set to `value` (a whole section, given as a dict,
    sets only the fields it names)."""
    parts = path.split(".")
    node = d
    for i, p in enumerate(parts[:-1]):
        if not isinstance(node.get(p), dict):
            prefix = ".".join(parts[: i + 1])
            raise ConfigError([f"unknown field {path!r}: {prefix!r} is not a config section{suggest(path, known)}"])
        node = node[p]
    leaf = parts[-1]
    if leaf not in node:
        raise ConfigError([f"unknown field {path!r}{suggest(path, known)}"])
    node[leaf] = {**node[leaf], **value} if isinstance(node[leaf], dict) and isinstance(value, dict) else value
    return d


def describe(cls, prefix: str = "") -> list[tuple[str, str, str, str, str]]:
    """(path, type, default, static|dynamic, doc) of every field, for `--help`."""
    rows = []
    default_obj = cls()
    for f in dataclasses.fields(cls):
        if is_section(f):
            rows += describe(section_type(cls, f), f"{prefix}{f.name}.")
            continue
        v = getattr(default_obj, f.name)
        shown = json.dumps(list(v) if isinstance(v, tuple) else v)
        rows.append((prefix + f.name, _annotation(cls, f), shown, f.metadata.get("kind", ""), f.metadata.get("doc", "")))
    return rows


def kinds(cls, prefix: str = "") -> dict[str, str]:
    """{path: 'static' | 'dynamic'} of every field of a section tree."""
    return {row[0]: row[3] for row in describe(cls, prefix)}
