"""The packages' layers point one way (README "What is here"): an import that reaches up a layer, or any import
cycle between modules, fails here.  Imports inside functions count too, so no lazy import can hide a cycle."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("envs", "policies", "rl_veteranad")
# The folders are the layers, low to high; a module's layer is that of the deepest of these folders holding it
LAYER_FOLDERS = ("rl_veteranad/common", "envs", "rl_veteranad/model", "policies", "rl_veteranad/data", "rl_veteranad")
LAYER_NAMES = ("shared helpers", "simulation", "networks", "policies", "data", "applications")
APPLICATIONS = LAYER_FOLDERS.index("rl_veteranad")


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
    """The layer of the deepest LAYER_FOLDERS folder holding ``module`` (a dotted name)."""
    path = module.replace(".", "/")
    holding = [f for f in LAYER_FOLDERS if path == f or path.startswith(f + "/")]
    assert holding, f"{module} is in none of the layer folders {LAYER_FOLDERS}"
    return LAYER_FOLDERS.index(max(holding, key=len))


def alias_target(source: str) -> str | None:
    """The module a command alias runs, or None when ``source`` is not an alias.

    An alias keeps a documented ``python -m`` path working after its code moved up a layer (``python -m
    envs.evaluate`` runs ``rl_veteranad/eval/evaluate.py``): a docstring, ``from X import main`` and ``if __name__ ==
    "__main__": main()``, nothing else, so it couples its folder to nothing but the name.
    """
    body = ast.parse(source).body
    if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
        body = body[1:]
    if len(body) != 2 or not isinstance(body[0], ast.ImportFrom) or not isinstance(body[1], ast.If):
        return None
    imported, guard = body
    if [a.name for a in imported.names] != ["main"] or any(a.asname for a in imported.names) or guard.orelse:
        return None
    expected = ast.parse('if __name__ == "__main__":\n    main()').body[0]
    return imported.module if ast.dump(guard) == ast.dump(expected) else None


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = module_names()
    return {name: imports_of(path, modules) - {name} for name, path in modules.items()}


@pytest.fixture(scope="module")
def aliases() -> dict[str, str]:
    return command_aliases()


def command_aliases() -> dict[str, str]:
    """{alias module: the module it runs} over the packages."""
    return {m: target for m, path in module_names().items() if (target := alias_target(path.read_text()))}


def test_every_module_has_a_layer(graph):
    assert [layer(m) for m in ("rl_veteranad.common.cli", "envs.rollout", "rl_veteranad.model.agents_mlp",
                               "policies.oracles", "rl_veteranad.data.anchors", "rl_veteranad.eval.video",
                               "rl_veteranad.train.ppo_val", "rl_veteranad.demo")] == [0, 1, 2, 3, 4, 5, 5, 5]
    assert all(layer(m) in range(len(LAYER_FOLDERS)) for m in graph)


def test_no_module_imports_a_higher_layer(graph, aliases):
    upward = [f"{m} ({LAYER_NAMES[layer(m)]}) imports {d} ({LAYER_NAMES[layer(d)]})"
              for m, deps in sorted(graph.items()) if m not in aliases
              for d in sorted(deps) if layer(d) > layer(m)]
    assert upward == []


def test_the_aliases_are_the_documented_commands_and_run_an_application(aliases):
    assert aliases == {"envs.evaluate": "rl_veteranad.eval.evaluate", "rl_veteranad.ppo": "rl_veteranad.train.ppo",
                       "rl_veteranad.pretrain": "rl_veteranad.train.pretrain"}
    for target in aliases.values():
        assert layer(target) == APPLICATIONS and "\ndef main(" in module_names()[target].read_text(), target


def test_a_module_with_anything_more_than_the_alias_is_no_alias():
    alias = '"""The doc."""\n\nfrom a.b import main\n\nif __name__ == "__main__":\n    main()\n'
    assert alias_target(alias) == "a.b" and alias_target(alias.split("\n\n", 1)[1]) == "a.b"
    assert alias_target(alias + "SPEED = 1\n") is None
    assert alias_target(alias.replace("import main", "import main, helper")) is None
    assert alias_target(alias.replace("import main", "import main as run")) is None
    assert alias_target(alias.replace("    main()", "    main()\n    print()")) is None
    assert alias_target(alias.replace("__main__", "__mp_main__")) is None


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
    assert layer("envs.driving_env") < layer("policies.registry") < layer("rl_veteranad.eval.evaluate")


def test_the_network_layer_knows_nothing_of_the_simulator(graph):
    for module in (m for m in graph if layer(m) == LAYER_FOLDERS.index("rl_veteranad/model")):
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
    """The modules and packages an ``applications`` row names: ``folder/{a,b}.py``, ``folder/a.py`` and
    ``folder/package/``, as dotted names."""
    listed = set()
    for folder, names in re.findall(r"([\w/]+)/\{([\w,\s]+)\}\.py", text):  # a list may wrap onto the next line
        listed |= {f"{folder.replace('/', '.')}.{name.strip()}" for name in names.split(",")}
    listed |= {path.replace("/", ".") for path in re.findall(r"(?<![\w/{])(\w+(?:/\w+)+)\.py", text)}
    listed |= {path.replace("/", ".") for path in re.findall(r"(?<![\w/{])(\w+/\w+)/(?=[,\s]|$)", text)}
    return listed


def application_parts() -> set[str]:
    """What the applications folder holds beside the lower layers' folders: its packages and modules, dotted."""
    folder = ROOT / LAYER_FOLDERS[APPLICATIONS]
    lower = {ROOT / f for f in LAYER_FOLDERS[:APPLICATIONS]}
    parts = {p for p in folder.iterdir() if p not in lower and p.name != "__init__.py"
             and ((p.is_dir() and (p / "__init__.py").exists()) or p.suffix == ".py")}
    return {".".join(p.relative_to(ROOT).with_suffix("").parts) for p in parts}


def check_the_layer_picture(readme: str) -> None:
    """README "What is here" draws one row per layer, top (applications) to bottom: LAYER_FOLDERS from the top
    down, and an applications row that names exactly the applications folder's packages and modules and the
    command aliases."""
    rows = picture_rows(readme_section(readme, README_SECTION))
    names = [name for name, _ in rows]
    expected = ["applications", *(f"{f}/" for f in reversed(LAYER_FOLDERS[:APPLICATIONS]))]
    assert names == expected, f"the layer picture's rows are {names}; expected the layer folders from the top: {expected}"
    listed = application_modules(rows[0][1])
    applications = application_parts() | set(command_aliases())
    assert listed, "the picture's applications row names no module"
    assert applications == listed, (f"the applications the README picture leaves out: {sorted(applications - listed)}; "
                                    f"the picture's that are not applications: {sorted(listed - applications)}")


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
    with pytest.raises(AssertionError, match=r"not applications: \['rl_veteranad.eval.nowhere'\]"):
        extra = readme.replace("rl_veteranad/eval/ ", "rl_veteranad/eval/ rl_veteranad/eval/nowhere.py ")
        check_the_layer_picture(extra)
    with pytest.raises(AssertionError, match="expected the layer folders from the top"):
        check_the_layer_picture(readme.replace("\npolicies/ ", "\npolicy/ "))
