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
    **dict.fromkeys(("rl_veteranad.pretrain", "rl_veteranad.ppo", "rl_veteranad.ppo_collectors",
                     "rl_veteranad.ppo_faults", "rl_veteranad.ppo_objective", "rl_veteranad.ppo_optimizer",
                     "rl_veteranad.ppo_policy", "rl_veteranad.ppo_val", "rl_veteranad.demo", "rl_veteranad.data",
                     "rl_veteranad.anchors", "rl_veteranad.open_loop_metrics", "rl_veteranad.cli",
                     "rl_veteranad.commands", "rl_veteranad.run_configs", "envs.evaluate", "envs.video", "envs.plots",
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


README_SECTION = "What is here"  # the README section whose fenced block draws the layers


def readme_section(text: str, heading: str) -> str:
    """The body of the README's ``## heading`` section, up to the next heading of its level or above."""
    match = re.search(rf"^## {re.escape(heading)}[ \t]*\n(.*?)(?=^#{{1,2}} |\Z)", text, re.M | re.S)
    assert match, f'README.md has no "## {heading}" section, which draws the layers that tests/test_layers.py checks'
    return match.group(1)


def picture_rows(section: str) -> list[tuple[str, str]]:
    """The rows of the section's first fenced block, the layer picture, top to bottom: (the row's name, such as
    ``applications`` or ``policies/``, its text with its indented continuation lines); the arrows between rows
    are left out."""
    block = re.search(r"^```[^\n]*\n(.*?)^```", section, re.M | re.S)
    assert block, f'README "{README_SECTION}" has no fenced block: the layer picture is missing'
    rows: list[tuple[str, str]] = []
    for line in block.group(1).splitlines():
        if not line.strip() or set(line.strip()) <= {"^", "|"}:
            continue
        if line[0].isspace():
            assert rows, f"the layer picture starts with an indented line: {line!r}"
            rows[-1] = (rows[-1][0], f"{rows[-1][1]} {line.strip()}")
        else:
            name, _, text = line.partition(" ")
            rows.append((name, text.strip()))
    return rows


def application_modules(text: str) -> set[str]:
    """The modules and packages an ``applications`` row names: ``folder/{a,b}.py`` and ``folder/package/``."""
    listed = set()
    for folder, names in re.findall(r"([\w/]+)/\{([\w,\s]+)\}\.py", text):  # a list may wrap onto the next line
        listed |= {f"{folder.replace('/', '.')}.{name.strip()}" for name in names.split(",")}
    listed |= {path.replace("/", ".") for path in re.findall(r"(?<![\w/{])(\w+/\w+)/(?=[,\s]|$)", text)}
    return listed


def check_the_layer_picture(readme: str) -> None:
    """README "What is here" draws one row per layer, top (applications) to bottom, each folder row a package of
    that layer in LAYERS, and its applications row names exactly what LAYERS calls an application."""
    rows = picture_rows(readme_section(readme, README_SECTION))
    names = [name for name, _ in rows]
    assert len(rows) == len(LAYER_NAMES) and names[0] == "applications", (
        f"the layer picture's rows are {names}; expected applications, then one folder per layer below it")
    folders = [name.rstrip("/").replace("/", ".") for name in names[1:]]
    known = [layer(f) if any(f == p or f.startswith(p + ".") for p in LAYERS) else None for f in folders]
    assert known == list(range(len(LAYER_NAMES) - 2, -1, -1)), (
        f"the picture's folders {folders} are not LAYERS' layers from the top down")
    listed = application_modules(rows[0][1])
    applications = {m for m, level in LAYERS.items() if level == 4}
    assert listed, "the picture's applications row names no module"
    assert applications == listed, (f"LAYERS' applications the README picture leaves out: "
                                    f"{sorted(applications - listed)}; the picture's that LAYERS does not have: "
                                    f"{sorted(listed - applications)}")


def test_the_readme_picture_draws_the_layers_and_names_every_application_module():
    check_the_layer_picture((ROOT / "README.md").read_text())


def test_the_picture_check_fails_where_the_picture_moved_or_lost_a_module():
    readme = (ROOT / "README.md").read_text()
    with pytest.raises(AssertionError, match='README.md has no "## What is here" section'):
        check_the_layer_picture(readme.replace("## What is here", "## Where things are"))
    with pytest.raises(AssertionError, match="the layer picture is missing"):
        check_the_layer_picture(readme.replace("```\napplications", "applications"))
    with pytest.raises(AssertionError, match=r"leaves out: \[[^\]]*'rl_veteranad.pretrain'"):
        check_the_layer_picture(readme.replace("{pretrain,", "{"))
