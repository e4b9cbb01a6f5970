"""The package's declared dependencies: every module the code imports is declared, every
declared requirement is bounded, and requirements.lock pins each one inside its range."""

import ast
import importlib.metadata as md
import pathlib
import sys
import tomllib

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = pathlib.Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def _requirements(extras=True):
    """The declared requirements; an extra that names another (`jaxuav[export]`) is not one."""
    reqs = [Requirement(r) for r in PYPROJECT["dependencies"]]
    if extras:
        for group in PYPROJECT["optional-dependencies"].values():
            reqs += [Requirement(r) for r in group]
    return [r for r in reqs if canonicalize_name(r.name) != "jaxuav"]


def _imported_modules(paths):
    """Top-level names of every absolute import in the given files."""
    names = set()
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names


def test_every_imported_package_is_declared():
    """A module the package, train.py or eval.py imports is the standard library's, jaxuav's
    own, or comes from a distribution named in pyproject.toml (its dependencies or an extra:
    an optional import is declared in the extra that brings it)."""
    files = [*(ROOT / "jaxuav").rglob("*.py"), ROOT / "train.py", ROOT / "eval.py"]
    third_party = _imported_modules(files) - set(sys.stdlib_module_names) - {"jaxuav", "__future__"}
    declared = {canonicalize_name(r.name) for r in _requirements()}
    providers = md.packages_distributions()
    undeclared = {}
    for name in sorted(third_party):
        # An optional package that is not installed here (wandb) is known by its own name.
        dists = {canonicalize_name(d) for d in providers.get(name, [name])}
        if not dists & declared:
            undeclared[name] = sorted(dists)
    assert not undeclared, f"imported but not declared in pyproject.toml: {undeclared}"


def test_every_requirement_has_lower_and_upper_bounds():
    loose = []
    for r in _requirements():
        ops = {s.operator for s in r.specifier}
        if "==" not in ops and not ({">=", ">"} & ops and {"<", "<="} & ops):
            loose.append(str(r))
    assert not loose, f"requirements without a tested range: {loose}"


def test_the_lock_pins_every_requirement_inside_its_range():
    """requirements.lock (written by `uv pip compile pyproject.toml --extra dev`, see
    docs/training.md) holds one version of every package a CPU install with the dev extra
    needs, each of the project's own requirements within its declared range."""
    pins = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        spec = line.split("#", 1)[0].strip()
        if spec:
            name, _, version = spec.partition("==")
            assert version, f"requirements.lock: {line!r} is not pinned with =="
            pins[canonicalize_name(name)] = version
    extras = PYPROJECT["optional-dependencies"]
    locked = _requirements(extras=False) + [Requirement(r) for r in extras["dev"] + extras["export"]
                                             if not r.startswith("jaxuav")]
    outside = {str(r): pins.get(canonicalize_name(r.name)) for r in locked
               if canonicalize_name(r.name) not in pins or not r.specifier.contains(pins[canonicalize_name(r.name)])}
    assert not outside, f"requirements.lock misses or pins outside the range: {outside}"
    assert len(pins) > len(locked)  # their own dependencies are pinned too
