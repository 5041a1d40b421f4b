"""Command line: `python -m app {serve,mission,sweep,vehicle,robots,config,cert}` (DESIGN section 6).

The wiring: the console and the headless mission run on the backend parts `[backend]` names
(app/backends/compose.py; `mission.backend` is the shorthand: "sim", the embedded simulator on a
scenario, or "ros2", robots and cameras on ROS 2 and the UAV on `mavlink.connection`, on the
scenario's site or `ros2.site`); `python -m app robots` is the simulated robot side for real
parts, in its own process; `python -m app sweep` runs many headless missions (app/sweep/).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from app.backends.compose import provider, uses_ros
from app.config import Config, load_config, render_toml, warn_command_line_secrets
from app.mavlink.transport import TransportError
from app.session import open_session, run_headless
from app.sim.scenario import Scenario, ScenarioError, check_seed, load_scenario
from app.sim.vehicle import main as vehicle_main
from app.web.server import serve as run_server
from pipeline.params import ParamError

DEFAULT_SCENARIO = "full_two_ugvs"


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="config file (default: config.toml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config.toml value (repeatable)")
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, help="built-in scenario name or a TOML file")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="python -m app", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    serve = sub.add_parser("serve", help="the operator console on the embedded simulator")
    _common(serve)
    mission = sub.add_parser("mission", help="a whole mission headless, as fast as the machine allows")
    _common(mission)
    mission.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    mission.add_argument("--report", default=None,
                         help="write the JSON report here (exit status 1 when the mission failed or was aborted)")
    sub.add_parser("sweep", help="many headless missions over scenarios, seeds and settings, on all cores or Ray",
                   add_help=False)
    sub.add_parser("vehicle", help="the simulated PX4 and its world alone, over UDP", add_help=False)
    sub.add_parser("robots", help="the simulated robot side in its own process (MAVLink UDP, ROS 2)", add_help=False)
    sub.add_parser("cert", help="a self-signed TLS certificate and key for an exposed console", add_help=False)
    cfg = sub.add_parser("config", help="print config.toml with every key, unit and range")
    _common(cfg)

    if argv[:1] == ["vehicle"]:  # the vehicle and the robots parse their own options
        return vehicle_main(argv[1:])
    if argv[:1] == ["cert"]:
        from app.web.tls import main as cert_main
        return cert_main(argv[1:])
    if argv[:1] == ["sweep"]:
        from app.sweep.cli import main as sweep_main  # matplotlib and the engines only for a sweep
        return sweep_main(argv[1:])
    if argv[:1] == ["robots"]:
        from app.sim.robots import main as robots_main  # rclpy only for the commands that speak ROS 2
        return robots_main(argv[1:])
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    warn_command_line_secrets(args.overrides)
    try:
        if args.command == "config":
            sys.stdout.write(render_toml(load_config(args.config, args.overrides)))
            return 0
        # the scenario's limits from the config as given; then its flight height and speed on top
        scenario = load_scenario(args.scenario, limits=load_config(args.config, args.overrides).sim.world)
        if getattr(args, "seed", None) is not None:
            check_seed("--seed", args.seed)
        # the scenario's flight height and speed, unless --set says otherwise
        config = load_config(args.config, scenario.site().config_overrides() + args.overrides)
        backends = _provider(config, scenario)
    except (ParamError, ScenarioError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.command == "serve":
        return run_server(config, backends)
    try:
        session = open_session(backends, config, seed=args.seed)
    except TransportError as exc:  # e.g. mavlink.connection's port held by another process
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        report = run_headless(session)
    finally:
        session.close()
    text = json.dumps(report, indent=2)
    if args.report:
        with open(args.report, "w") as f:
            f.write(text + "\n")
    else:
        print(text)
    # a script or CI step sees a failed or aborted mission in the exit status, not only in the report
    return 0 if report["phase"] in ("done", "map_initialised") else 1


def _provider(config: Config, scenario: Scenario):
    if not uses_ros(config) or config.ros2.site:
        return provider(config, scenario)
    # rclpy only for ROS parts: `make run` starts the embedded default with no ROS at all
    from app.sim.robots import RemoteTruth

    # the scenario's truth scores a simulated robot side (`app robots`, heard on ROS); a site file has none
    return provider(config, scenario, truth=RemoteTruth(scenario))


if __name__ == "__main__":
    sys.exit(main())
