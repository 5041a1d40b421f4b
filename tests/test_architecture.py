"""The layout's rules, read from the source (ast): the packages in one layer order, every import
running down it (so no cycle, by package, not only by module); only the simulator, its backend,
the evaluation and the wiring import the simulator; one package touches rclpy; pipeline/ is pure;
the mission reaches the world only through the backend interfaces."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("app", "pipeline")
WIRING = {"app/__main__.py"}  # the CLI chooses the backend provider
# every package (pipeline/, each app/ package, each app/*.py module) in its layer, lowest first: a
# module imports only from its own package or from a lower layer
LAYERS = (
    ("pipeline",),
    ("app.config",),
    ("app.site",),
    ("app.interfaces",),  # the boundary: message dataclasses and the device interfaces
    ("app.mavlink",),
    ("app.ros2",),  # the only package that touches rclpy
    ("app.sim",),
    ("app.backends",),
    ("app.mission",),
    ("app.evaluation", "app.export"),
    ("app.session",),
    ("app.replay",),
    ("app.console",),  # the console service: the mission runner and the actions of the page and the 3D view
    ("app.viz",),
    ("app.web",),
    ("app.sweep",),  # wiring too: many headless missions on the simulator, in worker processes
    ("app.__main__", "app"),
)
SIMULATOR_USERS = ("app.sim", "app.backends.sim", "app.evaluation", "app.sweep")  # and WIRING
PURE_FORBIDDEN = {"time", "threading", "socket", "asyncio", "multiprocessing", "app", "fastapi", "viser", "pymavlink",
                  "uvicorn", "rclpy"}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(path: Path) -> set[str]:
    """Every module a file imports, anywhere in it (TYPE_CHECKING blocks and functions included)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in MODULES}
    return found


def _project_imports(name: str) -> set[str]:
    out = set()
    for imp in _imports(MODULES[name]):
        while imp and imp not in MODULES:
            imp = imp.rpartition(".")[0]
        if imp and imp != name and not name.startswith(imp + "."):  # a package's own __init__ is no edge
            out.add(imp)
    return out


def test_there_is_no_import_cycle():
    graph = {m: _project_imports(m) for m in MODULES}
    state: dict[str, int] = {}

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                pytest.fail("import cycle: " + " -> ".join(stack[stack.index(n):] + [m, n]) if n in stack
                            else f"import cycle through {m} -> {n}")
            if n not in state:
                visit(n, stack + [m])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])


def package(module: str) -> str:
    """pipeline/ is one package; under app/, each subpackage and each module."""
    parts = module.split(".")
    return "pipeline" if parts[0] == "pipeline" else ".".join(parts[:2])


LEVEL = {p: i for i, layer in enumerate(LAYERS) for p in layer}


def test_every_package_has_a_layer():
    assert sorted({package(m) for m in MODULES} - set(LEVEL)) == []


def _upward(graph: dict[str, set[str]]) -> list[str]:
    """The edges of a module import graph that run up (or across) the layer order."""
    return sorted(f"{m} -> {n}" for m, ns in graph.items() for n in ns
                  if package(m) != package(n) and LEVEL[package(n)] >= LEVEL[package(m)])


def test_every_import_runs_down_the_layers():
    upward = _upward({m: _project_imports(m) for m in MODULES})
    assert not upward, "imports that run up (or across) the layer order:\n" + "\n".join(upward)


def test_the_layer_check_finds_an_upward_and_a_sideways_import():
    graph = {"app.mission.mission": {"app.web.server", "app.mission.events", "app.interfaces"},
             "app.export.rosbag": {"app.evaluation.report", "app.mission.mission"}}
    assert _upward(graph) == ["app.export.rosbag -> app.evaluation.report", "app.mission.mission -> app.web.server"]


def _may_import_the_simulator(path: Path) -> bool:
    rel = path.relative_to(ROOT).as_posix()
    module = ".".join(Path(rel).with_suffix("").parts)
    return rel in WIRING or any(module == u or module.startswith(u + ".") for u in SIMULATOR_USERS)


def test_only_the_simulator_its_backend_the_evaluation_and_the_wiring_import_app_sim():
    offenders = sorted(f"{p.relative_to(ROOT)} imports {imp}" for m, p in MODULES.items()
                       if not _may_import_the_simulator(p)
                       for imp in _imports(p) if imp == "app.sim" or imp.startswith("app.sim."))
    assert not offenders, offenders


def test_only_app_ros2_touches_rclpy():
    offenders = sorted(f"{p.relative_to(ROOT)}" for m, p in MODULES.items() if package(m) != "app.ros2"
                       for imp in _imports(p) if imp.split(".")[0] == "rclpy")
    assert not offenders, offenders


def test_pipeline_is_pure():
    offenders = sorted(f"{p.relative_to(ROOT)} imports {imp}" for m, p in MODULES.items() if m.startswith("pipeline")
                       for imp in _imports(p) if imp.split(".")[0] in PURE_FORBIDDEN)
    assert not offenders, offenders


def test_the_mission_asks_the_backend_for_no_ground_truth():
    """ghosts() and ghost_scene() are the display's, truth() the evaluation's: the backend the
    mission holds has none of them (app/interfaces.py), and the mission asks for none."""
    from app.interfaces import Backend

    assert not {"ghosts", "ghost_scene", "truth", "display"} & set(dir(Backend))
    for path in (ROOT / "app" / "mission").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Attribute) and node.attr in ("ghosts", "ghost_scene", "truth", "true_pose", "display"):
                pytest.fail(f"{path.relative_to(ROOT)}:{node.lineno} reads .{node.attr}")
