"""The layer contract of the two packages: imports only point down, and no module is part of an import cycle.

Layers, from the bottom (``docs/architecture.md``)::

    dsafe_env ← shipped/configuration/executors ← models, diffusion, surrogate, drivers, data
              ← policies (evaluator, copilot, baselines, training, loading)
              ← guidance, partial diffusion, risk, recovery, trigger, alert ← controller, wrapper
              ← evaluation ← commands

Every import counts, module-level or inside a function. ``make lint`` and ``make test`` run this file.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("dsafe_env", "dsafe_agents")
FACADE_CONSTANTS = ("__version__",)  # plain values of the package facade, which imports nothing for them
LAYERS: tuple[tuple[str, ...], ...] = (
    ("dsafe_env",),
    ("dsafe_agents.shipped", "dsafe_agents.configuration", "dsafe_agents.executors", "dsafe_agents.devices"),
    ("dsafe_agents.models", "dsafe_agents.diffusion", "dsafe_agents.surrogate", "dsafe_agents.learned_surrogate",
     "dsafe_agents.drivers",
     "dsafe_agents.data"),
    ("dsafe_agents.policy", "dsafe_agents.evaluator", "dsafe_agents.copilot", "dsafe_agents.baselines",
     "dsafe_agents.training", "dsafe_agents.loading"),
    ("dsafe_agents.risk", "dsafe_agents.recovery", "dsafe_agents.guidance", "dsafe_agents.partial_diffusion",
     "dsafe_agents.trigger", "dsafe_agents.alert"),
    ("dsafe_agents.controller", "dsafe_agents.wrapper"),
    ("dsafe_agents.evaluation",),
    ("dsafe_agents.commands", "dsafe_agents.cli"),
)


def module_files() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def imports_of(name: str, path: Path, modules: set[str]) -> set[str]:
    """The project modules ``name`` imports (anywhere in the file)."""
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            names = [a.name for a in node.names if not (base == "dsafe_agents" and a.name in FACADE_CONSTANTS)]
            targets = [f"{base}.{n}" if f"{base}.{n}" in modules else base for n in names]
        else:
            continue
        for t in targets:
            while t and t not in modules:  # `import a.b.c` of a non-module attribute: its module
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def layer_of(name: str) -> int:
    best, depth = None, -1
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (name == p or name.startswith(p + ".")) and len(p) > depth:
                best, depth = i, len(p)
    if best is None:
        raise AssertionError(f"module {name} has no layer: add it to tests/test_layers.py LAYERS")
    return best


def graph() -> dict[str, set[str]]:
    files = module_files()
    mods = set(files)
    return {m: imports_of(m, p, mods) for m, p in files.items() if m != "dsafe_agents"}


def test_every_module_has_a_layer_and_imports_only_point_down():
    bad = []
    for mod, deps in graph().items():
        for dep in deps:
            if dep == "dsafe_agents":
                bad.append(f"{mod} imports the package facade dsafe_agents (import the module instead)")
            elif layer_of(dep) > layer_of(mod):
                bad.append(f"{mod} (layer {layer_of(mod)}) imports {dep} (layer {layer_of(dep)})")
    assert not bad, "\n".join(sorted(bad))


def cycles_of(g: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of ``g`` with more than one node (Tarjan)."""
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
            if w not in g:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return cycles


def test_no_import_cycle():
    cycles = cycles_of(graph())
    assert not cycles, f"import cycles: {cycles}"


def package_of(name: str) -> str:
    """The package a module belongs to: ``dsafe_agents.training.jobs`` is ``dsafe_agents.training``."""
    return ".".join(name.split(".")[:2])


def test_no_package_import_cycle():
    """No two packages import each other, through any chain of modules (training trains the baselines; the
    baselines do not import training)."""
    packages: dict[str, set[str]] = {}
    for mod, deps in graph().items():
        own = package_of(mod)
        packages.setdefault(own, set()).update(package_of(d) for d in deps if package_of(d) != own)
    cycles = cycles_of(packages)
    assert not cycles, f"package import cycles: {cycles}"
