"""The folders are the map: data flows drivers -> agent, and the numeric core stays pure.

Checked from the import graph (every ``import`` statement, at any depth in a module, followed
transitively through our own packages), not by importing anything.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OURS = ("agent", "drivers", "replay")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for pkg in OURS:
        for path in (ROOT / pkg).rglob("*.py"):
            name = _module_name(path)
            deps: set[str] = set()
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    deps.update(a.name for a in node.names)
                elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    deps.add(node.module)
                    # `from agent.monitor import mass` imports the submodule agent.monitor.mass
                    deps.update(f"{node.module}.{a.name}" for a in node.names)
            graph[name] = deps
    return graph


def _reach(graph: dict[str, set[str]], start: str) -> set[str]:
    """Every module (ours or third-party top level) that importing ``start`` can import."""
    seen: set[str] = set()
    todo = [start]
    while todo:
        mod = todo.pop()
        for dep in graph.get(mod, ()):
            # importing a.b.c imports the packages a and a.b first
            parts = dep.split(".")
            for i in range(1, len(parts) + 1):
                d = ".".join(parts[:i])
                if d.split(".")[0] in OURS and d not in graph:
                    continue  # a name imported from one of our modules, not a module
                if d not in seen:
                    seen.add(d)
                    if d in graph:
                        todo.append(d)
    return seen


GRAPH = _graph()


def test_monitor_core_never_reaches_transport_recording_or_viewer():
    core = [m for m in GRAPH if m.startswith("agent.monitor")]
    assert len(core) >= 15, core  # the test must see the package it guards
    for mod in core:
        reached = _reach(GRAPH, mod)
        banned = {d for d in reached if d.split(".")[0] in {"zenoh", "mcap", "rerun"}}
        banned |= {d for d in reached if d.startswith(("agent.service", "agent.view", "replay"))}
        allowed_drivers = {"drivers", "drivers.errors", "drivers.wire", "drivers.continuity"}
        # the sensor layout (load-cell ids) is built from a scenario's plain dataclasses, which
        # a scenario file (TOML, standard library only) can also describe
        allowed_drivers |= {"drivers.layout", "drivers.scenarios", "drivers.constants"}
        allowed_drivers |= {"drivers.scenario_file"}
        banned |= {d for d in reached if d.startswith("drivers") and d not in allowed_drivers}
        assert not banned, f"{mod} reaches {sorted(banned)}"


def test_drivers_never_import_the_agent_or_replay():
    for mod in GRAPH:
        if mod.startswith("drivers"):
            reached = {d for d in _reach(GRAPH, mod) if d.split(".")[0] in {"agent", "replay"}}
            assert not reached, f"{mod} reaches {sorted(reached)}"


def test_replay_never_imports_the_agent():
    for mod in GRAPH:
        if mod.startswith("replay"):
            reached = {d for d in _reach(GRAPH, mod) if d.split(".")[0] == "agent"}
            assert not reached, f"{mod} reaches {sorted(reached)}"


def test_cli_modules_are_not_imported_by_library_code():
    """A CLI module is a leaf: code that others import lives in a module of its own."""
    clis = {m for m in GRAPH if m.endswith("_cli")}
    for mod, deps in GRAPH.items():
        if mod == "agent.cli" or mod.endswith("_cli"):
            continue
        assert not (deps & clis), f"{mod} imports {sorted(deps & clis)}"


def test_the_root_error_and_the_constants_import_nothing_of_ours():
    """Every package derives its errors from drivers.errors: it must sit below all of them."""
    for mod in ("drivers.errors", "drivers.constants"):
        assert not {d for d in _reach(GRAPH, mod) if d.split(".")[0] in OURS}, mod
