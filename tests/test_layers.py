"""The packages' layers point one way (README "What is here"): an import that reaches up a layer, or any import
cycle between modules, fails here.  Imports inside functions count too, so no lazy import can hide a cycle."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("envs", "policies", "rl_veteranad")
# low to high; a module's layer is that of its longest matching prefix
LAYERS = {
    "rl_veteranad": 0, "rl_veteranad.common": 0,                     # shared helpers: config, files, pools, checkpoints
    "envs": 1,                                                        # simulation, scoring, sensors, labels, rollouts
    "rl_veteranad.model": 2,                                          # every network
    "policies": 3,                                                    # anything that drives
    **dict.fromkeys(("rl_veteranad.pretrain", "rl_veteranad.ppo", "rl_veteranad.ppo_utils",
                     "rl_veteranad.ppo_objective", "rl_veteranad.demo", "rl_veteranad.data", "rl_veteranad.anchors",
                     "rl_veteranad.open_loop_metrics", "rl_veteranad.cli", "rl_veteranad.commands",
                     "rl_veteranad.run_configs", "envs.evaluate", "envs.video", "envs.plots",
                     "envs.sensors_preview"), 4),
}
LAYER_NAMES = ("shared helpers", "envs", "rl_veteranad.model", "policies", "applications")


def module_names() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def imports_of(path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules a file imports, anywhere in it (``from pkg import sub`` names the submodule)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            subs = {f"{node.module}.{alias.name}" for alias in node.names} & set(modules)
            found |= subs or {node.module}
            if len(subs) < len(node.names):
                found.add(node.module)
    return {name for name in found if name in modules}


def layer(module: str) -> int:
    prefix = max((p for p in LAYERS if module == p or module.startswith(p + ".")), key=len)
    return LAYERS[prefix]


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = module_names()
    return {name: imports_of(path, modules) - {name} for name, path in modules.items()}


def test_every_module_has_a_layer(graph):
    assert all(isinstance(layer(m), int) for m in graph)
    assert layer("rl_veteranad.model.agents_mlp") == 2 and layer("envs.rollout") == 1 and layer("envs.video") == 4


def test_no_module_imports_a_higher_layer(graph):
    upward = [f"{m} ({LAYER_NAMES[layer(m)]}) imports {d} ({LAYER_NAMES[layer(d)]})"
              for m, deps in sorted(graph.items()) for d in sorted(deps) if layer(d) > layer(m)]
    assert upward == []


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for dep in sorted(graph[node]):
            if state.get(dep) == 1:
                return path[path.index(dep):] + [dep]
            if dep not in state and (cycle := visit(dep)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_no_import_cycle(graph):
    cycle = find_cycle(graph)
    assert cycle is None, " -> ".join(cycle)


def test_the_checks_catch_a_cycle_and_an_upward_import():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
    assert layer("envs.driving_env") < layer("policies.registry") < layer("envs.evaluate")


def test_the_network_layer_knows_nothing_of_the_simulator(graph):
    for module in (m for m in graph if layer(m) == LAYERS["rl_veteranad.model"]):
        tree = ast.parse(module_names()[module].read_text())
        names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        assert not {n for n in names if n.split(".")[0] in ("highway_env", "gymnasium")}, module


def test_the_readme_picture_names_every_application_module():
    """README "What is here" draws the layers; its applications row must list what LAYERS calls an application."""
    readme = (ROOT / "README.md").read_text()
    picture = readme[readme.index("applications   "):readme.index("policies/      anything that drives")]
    listed = set()
    for folder, names in re.findall(r"(\w+)/\{([\w,]+)\}\.py", picture):
        listed |= {f"{folder}.{name}" for name in names.split(",")}
    listed |= {path.rstrip("/").replace("/", ".") for path in re.findall(r"(\w+/\w+)/(?=[,\s])", picture)}
    applications = {m for m, level in LAYERS.items() if level == 4}
    assert applications == listed
