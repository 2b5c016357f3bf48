"""The house matches its floors: imports only run downwards, no circles, one definition per shared idea.

Every import counts, also one inside a function (a lazy import that closes a circle is still a
circle). The floors and the rule are written down in docs/architecture.md §10.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS: tuple[str, ...] = (
    "protocol",
    "services.transport",
    "services.sim",
    "services.perception",
    "services.policy",
    "services.shore_station",
    "services.mixer_trainer",
    "services.fleet",
)
"""Bottom to top: a room may import its own floor and the floors below, never one above."""


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _sources() -> dict[str, Path]:
    files = [*ROOT.glob("protocol/**/*.py"), *ROOT.glob("services/**/*.py")]
    return {_module_name(p): p for p in files}


def _imports(path: Path, modules: set[str]) -> set[str]:
    """Every project module `path` imports, at the top or inside a function."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from services.sim import cli` imports services.sim.cli; `from x.y import name` imports x.y
            names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name:
                found.add(name)
    return found


def _layer(module: str) -> int:
    for i, prefix in reversed(list(enumerate(LAYERS))):
        if module == prefix or module.startswith(prefix + "."):
            return i
    raise AssertionError(f"{module} is on no floor: add its package to LAYERS and to docs/architecture.md §10")


GRAPH = {m: _imports(p, set(_sources())) - {m} for m, p in _sources().items()}


def test_every_module_is_on_a_floor():
    for module in GRAPH:
        if module in ("services",):
            continue
        _layer(module)


def test_no_import_runs_up_a_floor():
    upward = [
        f"{m} (floor {LAYERS[_layer(m)]}) imports {t} (floor {LAYERS[_layer(t)]})"
        for m, targets in sorted(GRAPH.items())
        if m != "services"
        for t in sorted(targets)
        if t != "services" and _layer(t) > _layer(m)
    ]
    assert not upward, "imports that run up the floors:\n" + "\n".join(upward)


def test_the_import_graph_has_no_circle():
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for t in sorted(GRAPH.get(m, ())):
            if state.get(t) == 1:
                cycles.append(stack[stack.index(t) :] + [t])
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)
    assert not cycles, "import circles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_the_checker_sees_lazy_imports_and_upward_arrows(tmp_path):
    src = tmp_path / "mod.py"
    src.write_text("def f():\n    from services.fleet.cli import main\n    import protocol.keys\n")
    modules = set(_sources())
    assert _imports(src, modules) == {"services.fleet.cli", "protocol.keys"}
    assert _layer("services.fleet.cli") > _layer("services.sim.core")


# One definition per shared idea: the name is bound at module level in exactly one file.
SHARED = {
    "N_ACTIONS": "protocol/actions.py",
    "ACTION_NAMES": "protocol/actions.py",
    "ACTION_DIRS": "protocol/actions.py",
    "HEADINGS_RAD": "protocol/actions.py",
    "HOLD": "protocol/actions.py",
    "CELL_M": "protocol/coverage.py",
    "SWATH_RADIUS_M": "protocol/coverage.py",
    "grid_shape": "protocol/coverage.py",
    "parse_faults": "protocol/faults.py",
    "load_faults": "protocol/faults.py",
    "summarise": "services/sim/metrics.py",
    "add_scenario_arguments": "services/sim/config.py",
    "SCENARIOS": "services/sim/config.py",
    "run_episodes": "services/mixer_trainer/evaluation.py",
}


def _top_level_names(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.FunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            names |= {t.id for t in node.targets if isinstance(t, ast.Name)}
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
    return names


@pytest.mark.parametrize("name", sorted(SHARED))
def test_each_shared_idea_has_one_definition(name):
    where = sorted(str(p.relative_to(ROOT)) for p in _sources().values() if name in _top_level_names(p))
    assert where == [SHARED[name]], f"{name} is defined in {where}, want only {SHARED[name]}"
    assert "summarize" not in {n for p in _sources().values() for n in _top_level_names(p)}


def test_no_inline_copy_of_the_action_headings_or_the_coverage_numbers():
    pattern = re.compile(r"pi\s*/\s*4|cell_m: float = 5\.0|swath\w*: float = 7\.5")
    hits = [
        f"{p.relative_to(ROOT)}:{i}"
        for p in _sources().values()
        if p.name not in ("actions.py", "coverage.py")
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert not hits, f"copies of a shared definition: {hits}"


def test_code_points_only_inside_the_repo():
    pattern = re.compile(r"DESIGN|PAPER\.md|\.\./shared|STYLE\.md")
    hits = [
        f"{p.relative_to(ROOT)}:{i}"
        for p in [*_sources().values(), *ROOT.glob("benchmarks/*.py"), *ROOT.glob("tests/*.py"), *ROOT.glob("docs/*.md"), ROOT / "README.md"]
        if p != Path(__file__)
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert not hits, f"references to documents outside the repository: {hits}"
    refs = {
        int(n)
        for p in [*_sources().values(), *ROOT.glob("docs/*.md")]
        for n in re.findall(r"docs/architecture\.md §(\d+)", p.read_text())
    }
    sections = {int(n) for n in re.findall(r"^## (\d+)\.", (ROOT / "docs" / "architecture.md").read_text(), re.M)}
    assert refs <= sections, f"references to missing sections of docs/architecture.md: {sorted(refs - sections)}"


def test_every_service_folder_names_its_job_and_its_seam():
    for pkg in sorted(ROOT.glob("services/*/__init__.py")):
        doc = ast.get_docstring(ast.parse(pkg.read_text())) or ""
        assert len(doc.split()) >= 12, f"{pkg.relative_to(ROOT)}: the opening docstring must name the folder's one job and its public seam"
        assert "seam" in doc.lower(), f"{pkg.relative_to(ROOT)}: say what the public seam is ('Public seam: ...')"
