"""The static import graph of tse_fb/, estimators/, bridges/ and programs/: the arrows run down.

``programs`` -> ``estimators``, ``bridges`` -> ``tse_fb``: tse_fb/ is the bottom layer, without cycles,
estimators/ and bridges/ do not import each other, and nothing imports programs/ but programs/ itself
(the command line loads a program by its name, at run time).

Every import counts, also one inside a function (a lazy import is still a
dependency: the tune <-> tune_report loop was one). The graph is read with
``ast``, so the test needs no import of the packages themselves.
"""
from __future__ import annotations

import ast
import collections
import subprocess
import sys
from pathlib import Path

from conftest import REPO, subprocess_env

PACKAGES = ("tse_fb", "estimators", "bridges", "programs")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))}


def import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (anywhere in its source)."""
    mods = _modules()
    graph: dict[str, set[str]] = collections.defaultdict(set)
    for name, path in mods.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[:len(package.split(".")) - node.level + 1]
                    module = ".".join(base + ([node.module] if node.module else []))
                else:
                    module = node.module
                targets = [module] + [f"{module}.{a.name}" for a in node.names]
            else:
                continue
            graph[name].update(t for t in targets if t in mods and t != name)
        graph.setdefault(name, set())
    return dict(graph)


def cycles(graph: dict[str, set[str]], nodes: set[str]) -> list[list[str]]:
    """The cycles a depth-first search meets among ``nodes`` (each as a closed path)."""
    state: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def visit(u):
        state[u] = 1
        stack.append(u)
        for v in sorted(graph[u] & nodes):
            if state.get(v) == 1:
                found.append(stack[stack.index(v):] + [v])
            elif v not in state:
                visit(v)
        stack.pop()
        state[u] = 2

    for n in sorted(nodes):
        if n not in state:
            visit(n)
    return found


def test_graph_sees_the_imports():
    graph = import_graph()
    assert "tse_fb.kinematics" in graph["tse_fb.frames"]            # from . import kinematics
    assert "tse_fb.frames" in graph["bridges.motive_sim"]            # from tse_fb.frames import ...
    assert "tse_fb.loop_model" in graph["tse_fb.tune_report"]        # from .loop_model import ...
    assert "tse_fb.tune_report" in graph["tse_fb.tune"]
    # a lazy import inside a function counts, and a cycle through one is found
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}, {"a", "b", "c"}) == [["a", "b", "c", "a"]]
    assert cycles({"a": {"b"}, "b": set()}, {"a", "b"}) == []


def test_no_import_cycle_within_tse_fb():
    graph = import_graph()
    core = {m for m in graph if m.split(".")[0] == "tse_fb"}
    assert cycles(graph, core) == []


def test_tse_fb_imports_nothing_above_it():
    graph = import_graph()
    upward = {m: sorted(t for t in targets if t.split(".")[0] != "tse_fb")
              for m, targets in graph.items() if m.split(".")[0] == "tse_fb"}
    assert {m: t for m, t in upward.items() if t} == {}, "tse_fb/ is the bottom layer"


def test_nothing_imports_the_programs():
    graph = import_graph()
    bad = {m: sorted(t for t in ts if t.split(".")[0] == "programs") for m, ts in graph.items()
           if m.split(".")[0] != "programs" and any(t.split(".")[0] == "programs" for t in ts)}
    assert bad == {}, f"the programs are the top layer; imported by: {bad}"


def test_estimators_and_bridges_do_not_import_each_other():
    graph = import_graph()
    for low, high in (("estimators", "bridges"), ("bridges", "estimators")):
        bad = {m: sorted(t for t in ts if t.split(".")[0] == high) for m, ts in graph.items()
               if m.split(".")[0] == low and any(t.split(".")[0] == high for t in ts)}
        assert bad == {}, f"{low}/ imports {high}/: {bad}"


def test_tune_and_its_report_import_alone_in_either_order():
    for first, second in (("tse_fb.tune_report", "tse_fb.tune"), ("tse_fb.tune", "tse_fb.tune_report")):
        code = f"import {first}, {second}, sys; assert 'tse_fb.loop_model' in sys.modules"
        r = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=subprocess_env(), capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, r.stderr
