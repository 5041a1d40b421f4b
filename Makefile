# make run: start the console on the embedded simulator. make test: lint, types, then the whole suite.
# make test-fast: lint, types and the tests that are not slow, browser or ros (minutes, no Chromium).
# Both create .venv/ and install what is missing, once: the stamp files make a second run skip it.
PY      := python3.11
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
SYSSTAMP := $(VENV)/.system-libs
CHROMIUM := /usr/bin/chromium

.PHONY: run test test-fast lint bench clean

run: $(STAMP)
	$(VPY) -m app serve

# ROS 2 discovery stays on this machine in tests and benchmarks (each ROS test picks its own domain).
# The ROS 2 tests (marker ros, tests/conftest.py) run first, in a pytest process of their own: they fly the simulated
# PX4 in real time, so nothing the other tests leave behind may starve them (late in a whole-suite
# run, leaked test consoles starved their offboard stream into PX4's offboard-loss hold), and so do
# the `realtime` ones (MAVSDK flying the vehicle process: beside another worker its hold drifted 12 cm).
# The others run on both cores (pytest-xdist), a module per worker so that a module's console starts once.
test: lint $(CHROMIUM)
	ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST $(VPY) -m pytest -m "ros or realtime"
	ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST $(VPY) -m pytest -m "not ros and not realtime" -n 2 --dist loadfile

# the markers are applied in tests/conftest.py and registered in pyproject.toml
test-fast: lint
	ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST $(VPY) -m pytest -m "not slow and not browser and not ros"

# ruff and mypy as pinned in the test extra, configured in pyproject.toml ([tool.ruff], [tool.mypy])
lint: $(STAMP)
	$(VPY) -m ruff check .
	$(VPY) -m mypy

bench: $(STAMP)
	for b in bench/*.py; do ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST $(VPY) $$b --quick || exit 1; done

$(VENV)/bin/python:
	@command -v $(PY) >/dev/null 2>&1 || { echo "Python 3.11 ($(PY)) is required"; exit 1; }
	$(PY) -m venv $(VENV)

# Open3D dlopens libusb-1.0 at import: without it every import of open3d fails. g++ compiles tf2_msgs.
$(SYSSTAMP): | $(VENV)/bin/python
	@if ! ldconfig -p | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq libusb-1.0-0; \
	  else echo "Missing system library: install the Debian package libusb-1.0-0 (sudo apt-get install libusb-1.0-0)"; exit 1; fi; \
	fi
	@if ! command -v g++ >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq g++; \
	  else echo "Missing compiler: install the Debian package g++ (sudo apt-get install g++)"; exit 1; fi; \
	fi
	touch $@

# tf2_msgs has no wheel: ros_msgs/tf2_msgs builds one from the rosidl generators the ROS 2 wheels installed
# (a few seconds of gcc), without build isolation since it needs them, with a setuptools that builds wheels itself.
TF2_MSGS := ros_msgs/tf2_msgs
$(STAMP): pyproject.toml $(TF2_MSGS)/setup.py $(TF2_MSGS)/pyproject.toml $(TF2_MSGS)/msg/TFMessage.msg $(SYSSTAMP) | $(VENV)/bin/python
	$(VPY) -m pip install -q -e '.[test]'
	$(VPY) -m pip install -q 'setuptools==80.9.0'
	$(VPY) -m pip install -q --no-build-isolation ./$(TF2_MSGS)
	touch $@

# The browser tests drive Debian's Chromium through Playwright (no browser download).
$(CHROMIUM):
	@if [ "$$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq chromium; \
	else echo "Missing browser: install the Debian package chromium"; exit 1; fi

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
