"""A real console for the API and browser tests: uvicorn serving `app.web.server.create_app` on a free loopback port."""

from __future__ import annotations

import secrets
import socket
import ssl
import tempfile
import threading
import time
from collections.abc import Callable

import httpx
import uvicorn

from app.config import load_config
from app.backends.compose import SimProvider
from app.sim.scenario import load_scenario
from app.web.auth import resolve_token
from app.web.server import SERVER_OPTIONS, create_app


# A quick console for tests: 20x real time (the console's fastest button; the survey's frame
# processing is slower than that here, so it runs flat out), in-memory MAVLink, and a lighter survey
# (3x the thesis speed, VGA colour, fewer processed frames) over the same code; the thesis-speed
# flight is what the mission benchmarks measure.
FAST = ("sim.world.speed=20.0", "sim.px4.transport=memory", "uav.speed_mps=0.3", "camera.color_width=640",
        "camera.color_height=480", "sim.camera.color_process_hz=5", "sim.camera.depth_process_hz=1")
RUNNING = ("survey", "exploration")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate: Callable[[], object], *, timeout_s: float, what: str, period_s: float = 0.1):
    """Poll `predicate` until it returns something truthy (returned) or fail after `timeout_s` of wall time."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(period_s)


class ConsoleServer:
    """`with ConsoleServer(...) as c:` runs the whole console (mission runner, optionally viser) until exit.

    `config_host` is what `server.host` says; the socket is always bound on 127.0.0.1, so a test of
    the off-loopback rules never listens beyond loopback. The console has a token (a random one
    unless `token` is given): `http` sends it as a script would, `anon` is a client without it, and
    `login_url` is the URL the console prints, which logs a browser in.
    """

    def __init__(self, *, scenario: str = "full_two_ugvs", overrides: tuple[str, ...] = (), view: bool = False,
                 config_host: str = "127.0.0.1", token: str | None = None):
        self.port = free_port()
        self.viser_port = free_port() if view else None
        # named parameter sets (app/web/param_sets.py) go to a directory of this console's own, never
        # to the user's data directory, unless the test names one; the live Foxglove server is off
        # unless a test asks for it (test consoles must not race for its port)
        self._sets_dir = tempfile.TemporaryDirectory(prefix="uavexp-sets-")
        # and its recordings to one of its own (unless the test names one): never the user's
        self._rec_dir = tempfile.TemporaryDirectory(prefix="uavexp-rec-")
        # "": none configured (the console takes UAVEXP_TOKEN or its token file, as `serve` does)
        self.token = secrets.token_urlsafe(16) if token is None else token
        sets = [f"server.host={config_host}", f"server.port={self.port}", f'server.token="{self.token}"',
                f'server.param_sets_dir="{self._sets_dir.name}"', "foxglove.port=0",
                f'recording.dir="{self._rec_dir.name}"', *overrides]
        if view:
            sets.append(f"server.viser_port={self.viser_port}")
        self.config = load_config(overrides=sets)
        self.provider = SimProvider(load_scenario(scenario))
        self.app = create_app(self.config, self.provider, view=view)
        server = self.config.server
        self.url = f"{'https' if server.tls_cert else 'http'}://127.0.0.1:{self.port}"
        if not self.token:  # where a user's script finds it: the environment or the token file
            self.token, _ = resolve_token(self.config.server)
        tls = {"ssl_certfile": server.tls_cert, "ssl_keyfile": server.tls_key} if server.tls_cert else {}
        self._server = uvicorn.Server(uvicorn.Config(self.app, host="127.0.0.1", port=self.port,
                                                     log_level="warning", lifespan="on", **SERVER_OPTIONS, **tls))
        self._thread = threading.Thread(target=self._server.run, name="uvicorn-test", daemon=True)
        self.login_url = f"{self.url}/?token={self.token}"
        # a self-signed console is trusted by its own certificate
        verify = ssl.create_default_context(cafile=server.tls_cert) if server.tls_cert else True
        self.http = httpx.Client(base_url=self.url, timeout=30.0, headers={"Authorization": f"Bearer {self.token}"},
                                 verify=verify)
        self.anon = httpx.Client(base_url=self.url, timeout=30.0, verify=verify)

    @property
    def console(self):
        return self.app.state.console

    def status(self) -> dict:
        r = self.http.get("/api/status")
        assert r.status_code == 200, r.text
        return r.json()

    def wait_preflight(self, *, timeout_s: float = 60.0) -> None:
        """Until the idle mission's preflight checks that time settles pass (the vehicle heard, its
        estimate, camera frames: about a simulated second after a start or reset), so that a launch
        is not refused; the battery's checks (its charge, its endurance) are left as the config makes them."""
        def settled() -> bool:
            return all(c["ok"] for c in self.status()["preflight"] if c["name"] not in ("battery", "endurance"))
        wait_for(settled, timeout_s=timeout_s, what="the preflight checks (link, estimate, camera) to pass")

    def __enter__(self) -> "ConsoleServer":
        self._thread.start()
        wait_for(lambda: self._server.started or not self._thread.is_alive(), timeout_s=60, what="uvicorn to start")
        assert self._server.started, "uvicorn did not start"
        self.wait_preflight()
        return self

    def __exit__(self, *exc) -> None:
        self.http.close()
        self.anon.close()
        self._server.should_exit = True
        self._thread.join(timeout=30)
        self._sets_dir.cleanup()
        self._rec_dir.cleanup()



def open_console_page(browser, url: str, *, width: int = 1600, height: int = 950, init_script: str | None = None,
                      on_websocket=None):
    """A Playwright page on the console, logged in through `url` (a ConsoleServer's login_url) and
    loaded (body[data-ready]); the page's JavaScript errors collect in `page.errors`. `init_script`
    runs first in every frame (the 3D view's too); `on_websocket(ws)` hears every WebSocket the
    page (or its frames) opens, from the first."""
    page = browser.new_page(viewport={"width": width, "height": height})
    if init_script:
        page.add_init_script(init_script)
    if on_websocket is not None:
        page.on("websocket", on_websocket)
    page.errors = []
    page.on("pageerror", lambda exc: page.errors.append(str(exc)))
    page.goto(url)
    page.wait_for_selector("body[data-ready]", timeout=30_000)
    return page
