"""The suite's markers, applied by module (registered in pyproject.toml):

- `browser`: drives Debian's Chromium through Playwright. Every tests/test_browser*.py and every
  module that names Playwright or CHROMIUM, except the modules in MIXED, whose browser tests carry
  `@pytest.mark.browser` themselves; a test of any module whose own code names Playwright but is
  not marked is a collection error, so none slips into the fast lane.
- `ros`: starts rclpy processes or nodes: every tests/test_ros2*.py and every module that imports
  rclpy or app.ros2 (at its top or inside a test; found in its syntax tree, not its text).
- `realtime`: flies the vehicle process in real time against an independent client (MAVSDK, a
  pymavlink script), marked where it is written; `make test` runs it with `ros`, alone.
- `slow`: a whole simulated flight or mission, or a wait of many seconds, marked on the test (or
  the module's `pytestmark`) where it is written.

`make test-fast` runs `-m "not slow and not browser and not ros"`.
"""

from __future__ import annotations

import ast
import atexit
import functools
import inspect
import os
import shutil
import tempfile
from pathlib import Path

import pytest

# The token file and cookie secret of every console the suite starts (app/web/auth.py) go to a
# runtime folder of the suite's, never the operator's: a test's logout or new secret ends none of
# the operator's sessions. Set before any console starts, so subprocesses inherit it too.
os.environ["XDG_RUNTIME_DIR"] = tempfile.mkdtemp(prefix="uavexp-tests-")
atexit.register(shutil.rmtree, os.environ["XDG_RUNTIME_DIR"], True)

# modules where only some tests drive a browser: those carry @pytest.mark.browser themselves
MIXED = frozenset({"test_cross_origin.py", "test_replay.py"})
ROS_MODULES = ("rclpy", "app.ros2")


@functools.cache
def _kinds(path: Path) -> frozenset[str]:
    """The markers a test module gets as a whole."""
    source = path.read_text()
    kinds = set()
    if path.name.startswith("test_browser") or (
            path.name not in MIXED and ("playwright" in source or "CHROMIUM" in source)):
        kinds.add("browser")
    if path.name.startswith("test_ros2") or _imports_ros(source):
        kinds.add("ros")
    return frozenset(kinds)


def _imports_ros(source: str) -> bool:
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "importorskip"
              and node.args and isinstance(node.args[0], ast.Constant)):
            names = [str(node.args[0].value)]  # pytest.importorskip("rclpy")
        else:
            continue
        if any(n == m or n.startswith(m + ".") for n in names for m in ROS_MODULES):
            return True
    return False


def _names_playwright(item: pytest.Item) -> bool:
    function = getattr(item, "function", None)
    try:
        return function is not None and "playwright" in inspect.getsource(function)
    except (OSError, TypeError):
        return False


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    unmarked = []
    for item in items:
        for kind in sorted(_kinds(Path(str(item.path)))):
            item.add_marker(kind)
        if item.get_closest_marker("browser") is None and _names_playwright(item):
            unmarked.append(item.nodeid)
    if unmarked:
        raise pytest.UsageError("these tests drive Playwright but are not marked browser (tests/conftest.py): "
                                + ", ".join(unmarked))
