"""What may import what (docs/ARCHITECTURE.md): the library never depends on the synthetic world,
and no two modules import each other at module level, directly or through others."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "uravatar"
SYNTHETIC_STEPS = ("synth_environment", "synth_phone", "synth_studio")


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, top_level_only: bool) -> set[str]:
    """uravatar modules ``path`` imports (``from a.b import c`` counts a.b, and a.b.c where that is a module)."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    found = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names if alias.name.startswith("uravatar"))
        elif (
            isinstance(node, ast.ImportFrom)
            and node.module
            and node.module.startswith("uravatar")
            and node.level == 0
        ):
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
    return found


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def test_only_the_synthetic_world_and_its_steps_import_it():
    offenders = []
    for name, path in MODULES.items():
        if name.startswith("uravatar.synth") or name.split(".")[-1] in SYNTHETIC_STEPS:
            continue
        used = sorted(
            m
            for m in _imports(path, top_level_only=False)
            if m == "uravatar.synth" or m.startswith("uravatar.synth.")
        )
        if used:
            offenders.append(f"{path.relative_to(REPO)} imports {', '.join(used)}")
    assert not offenders, "\n".join(offenders)


def test_no_import_cycles_at_module_level():
    graph = {
        name: {m for m in _imports(path, top_level_only=True) if m in MODULES and m != name}
        for name, path in MODULES.items()
    }
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    cycles = []

    def visit(name: str, stack: list[str]) -> None:
        state[name] = 1
        stack.append(name)
        for dep in sorted(graph[name]):
            if state.get(dep) == 1:
                cycles.append(" -> ".join(stack[stack.index(dep) :] + [dep]))
            elif dep not in state:
                visit(dep, stack)
        stack.pop()
        state[name] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [])
    assert not cycles, "\n".join(cycles)


def test_the_library_never_imports_a_step_and_steps_share_only_their_plumbing():
    offenders = []
    for name, path in MODULES.items():
        steps = {
            m for m in _imports(path, top_level_only=False) if m in MODULES and m.startswith("uravatar.steps")
        } - {"uravatar.steps", "uravatar.steps._common"}
        steps.discard(name)
        if steps:
            offenders.append(f"{path.relative_to(REPO)} imports {', '.join(sorted(steps))}")
    assert not offenders, "\n".join(offenders)
