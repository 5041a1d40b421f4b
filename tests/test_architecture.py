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
    ("app.samples",),  # the mission as typed samples: what every recording sink (ROS 2 ones too) takes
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
    ("app.sweep",),  # many headless missions in worker processes, on the simulator's scenarios through app.backends.sim
    ("app.__main__", "app"),
)
SIMULATOR_USERS = ("app.sim", "app.backends.sim", "app.evaluation")  # and WIRING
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


# --- the mission behind its views --------------------------------------------------------------

MISSION_API = {"step", "crash", "launch_survey", "resume_survey", "start_exploration", "abort",
               "emergency_stop", "release_stop", "guided", "set_params",  # commands
               "status", "snapshot", "findings", "events", "glance"}  # views
MISSION_SETUP = {"config", "site", "seed"}  # its given setup: the only public attributes
WHITE_BOX = {"bench/console_idle_trace.py": {"_uav"}}  # a leak trace measures the ground link's own buffers
HOLDERS = {"console", "session", "runner", "_console", "_session", "_runner"}  # what holds `.mission`


class _MissionReads:
    """By the code base's naming: a Mission is `console.mission` (session, runner), `self._mission`,
    `self.mission` in a module that imports Mission, a parameter `mission` or one annotated
    Mission, or a local name assigned from one of these (and from nothing else in its function)."""

    def __init__(self, tree: ast.Module):
        self.imports_mission = any(isinstance(n, ast.ImportFrom) and n.module == "app.mission.mission"
                                   and any(a.name == "Mission" for a in n.names) for n in ast.walk(tree))
        self.reads: list[tuple[int, str]] = []
        scopes = [tree, *(n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)))]
        for scope in scopes:
            names = self._names(scope)
            body = scope.body if isinstance(scope, ast.Module) else [*scope.body]
            for node in (n for stmt in body for n in ast.walk(stmt)):
                if isinstance(node, ast.Attribute) and self._is_mission(node.value, names):
                    self.reads.append((node.lineno, node.attr))
        self.reads = sorted(set(self.reads))

    def _is_mission(self, node: ast.expr, names: set[str]) -> bool:
        if isinstance(node, ast.Name):
            return node.id in names
        if isinstance(node, ast.BoolOp):
            return all(self._is_mission(v, names) for v in node.values)
        if isinstance(node, ast.Attribute) and node.attr in ("mission", "_mission"):
            holder = node.value
            if isinstance(holder, ast.Name) and holder.id == "self":
                return node.attr == "_mission" or self.imports_mission
            return (holder.attr if isinstance(holder, ast.Attribute) else getattr(holder, "id", None)) in HOLDERS
        return False

    def _names(self, scope: ast.AST) -> set[str]:
        names: set[str] = set()
        if isinstance(scope, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for arg in (*scope.args.posonlyargs, *scope.args.args, *scope.args.kwonlyargs):
                annotation = ast.unparse(arg.annotation) if arg.annotation is not None else ""
                if arg.arg in ("mission", "_mission") or annotation in ("Mission", "Mission | None"):
                    names.add(arg.arg)
        assigned = [(t, v) for n in ast.walk(scope) if isinstance(n, ast.Assign) for target in n.targets
                    for t, v in (zip(target.elts, n.value.elts) if isinstance(target, ast.Tuple)
                                 and isinstance(n.value, ast.Tuple) else [(target, n.value)])
                    if isinstance(t, ast.Name)]
        for _ in range(2):  # a name assigned from a name assigned from a mission
            names |= {t.id for t, v in assigned if self._is_mission(v, names)}
        return names - {t.id for t, v in assigned if not self._is_mission(v, names)}


def mission_reads(source: str) -> list[tuple[int, str]]:
    """(line, attribute) of every attribute read on a Mission in `source`."""
    return _MissionReads(ast.parse(source)).reads


def _outside_reads(rel: str, source: str) -> list[str]:
    allowed = MISSION_API | MISSION_SETUP | WHITE_BOX.get(rel, set())
    return [f"{rel}:{line} reads mission.{attr}" for line, attr in mission_reads(source) if attr not in allowed]


def test_nothing_outside_app_mission_reads_the_missions_insides():
    """app/ and bench/ read a Mission through its commands, views and setup only (tests are
    white-box: they inject faults into its parts)."""
    offenders = []
    for top in ("app", "bench"):
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = str(path.relative_to(ROOT))
            if not rel.startswith("app/mission/"):
                offenders += _outside_reads(rel, path.read_text())
    assert not offenders, offenders


def test_the_read_check_finds_an_inside_read():
    source = ("def f(console, runner):\n"
              "    m = console.mission\n"
              "    m.snapshot(); console.mission.status(); runner.mission.config.mission.explore\n"
              "    return m.fleet, console.mission._uav, config.mission.explore\n")
    assert _outside_reads("app/web/new.py", source) == ["app/web/new.py:4 reads mission._uav",
                                                        "app/web/new.py:4 reads mission.fleet"]


def _mission_class() -> ast.ClassDef:
    tree = ast.parse((ROOT / "app" / "mission" / "mission.py").read_text())
    return next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Mission")


def test_mission_has_at_most_15_public_methods_and_no_public_state():
    cls = _mission_class()
    methods = {n.name for n in cls.body if isinstance(n, ast.FunctionDef) and not n.name.startswith("_")}
    assert methods == MISSION_API and len(MISSION_API) <= 15
    init = next(n for n in cls.body if isinstance(n, ast.FunctionDef) and n.name == "__init__")
    attributes = {t.attr for n in ast.walk(init) if isinstance(n, ast.Assign) for t in n.targets
                  if isinstance(t, ast.Attribute) and isinstance(t.value, ast.Name) and t.value.id == "self"}
    assert {a for a in attributes if not a.startswith("_")} == MISSION_SETUP
