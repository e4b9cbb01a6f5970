"""The package's layers: sim < envs < agents and encoder < training < evaluation. No module
imports from a layer above its own, imports sit at module level unless a comment says why,
and the module graph has no cycle."""

import ast
import pathlib

PACKAGE = pathlib.Path(__file__).parent.parent / "jaxuav"
LAYERS = {"fields": 0, "orbax_logs": 0, "sim": 1, "envs": 2, "agents": 3, "encoder": 3, "training": 4, "evaluation": 5}


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        yield name, path


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.get(parts[1]) if len(parts) > 1 else None


def _imports(tree):
    """(imported jaxuav module, line, at module level) of every import in a module."""
    top = set(map(id, tree.body))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("jaxuav"):
            for alias in node.names:
                yield f"{node.module}.{alias.name}", node.lineno, id(node) in top
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno, id(node) in top
        elif isinstance(node, ast.ImportFrom):
            yield node.module or "", node.lineno, id(node) in top


def _resolve(name: str, known: set[str]) -> str | None:
    """The jaxuav module an import names (`jaxuav.sim.scene.SceneError` -> `jaxuav.sim.scene`)."""
    while name and name not in known:
        name = name.rpartition(".")[0]
    return name or None


def test_no_module_imports_from_a_layer_above_its_own():
    known = {name for name, _ in _modules()}
    wrong = []
    for name, path in _modules():
        own = _layer(name)
        for imported, line, _ in _imports(ast.parse(path.read_text())):
            target = _resolve(imported, known) if imported.startswith("jaxuav") else None
            if target is None or own is None:
                continue
            if _layer(target) is not None and _layer(target) > own:
                wrong.append(f"{path.name}:{line} imports {target}")
    assert not wrong, wrong


def test_imports_are_at_module_level_unless_a_comment_says_why():
    lazy = []
    for name, path in _modules():
        lines = path.read_text().splitlines()
        for imported, line, top in _imports(ast.parse(path.read_text())):
            said = "#" in lines[line - 1] or "#" in lines[line - 2]
            if not top and not said:
                lazy.append(f"{path.relative_to(PACKAGE.parent)}:{line} ({imported})")
    assert not lazy, lazy


def test_the_module_graph_has_no_cycle():
    known = {name for name, _ in _modules()}
    graph = {}
    for name, path in _modules():
        deps = set()
        for imported, _, top in _imports(ast.parse(path.read_text())):
            target = _resolve(imported, known) if imported.startswith("jaxuav") else None
            # A package's __init__ re-exporting its own modules is not a dependency on itself.
            if top and target and target != name and not target.startswith(name + "."):
                deps.add(target)
        graph[name] = deps
    state = {}

    def visit(node, stack):
        state[node] = "open"
        for dep in graph.get(node, ()):
            if state.get(dep) == "open":
                raise AssertionError(" -> ".join(stack + [node, dep]))
            if dep not in state:
                visit(dep, stack + [node])
        state[node] = "done"

    for node in graph:
        if node not in state:
            visit(node, [])
