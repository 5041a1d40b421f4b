"""`python -m app vehicle`: the simulated PX4 on its own, over UDP, for any ground station.

    python -m app vehicle [--scenario NAME|FILE] [--connect URL] [--seed N] [--set key=value ...]

By default the vehicle sends to `udpout:127.0.0.1:14540` (config `sim.px4.connection`),
where PX4 SITL's offboard link sends, so a pymavlink script listening on `udpin:0.0.0.0:14540`,
MAVSDK (`udp://:14540`) or QGroundControl (add a UDP link to port 14540) can fly it.
The vehicle runs on the wall clock, `sim.world.speed` times real time. With `mavlink.signing_key`
(or `signing_key_file`) set it signs what it sends and accepts only packets signed with that key.
Nothing a datagram holds can end the process: a step that raises is logged and the loop goes on.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

from app.config import load_config, warn_command_line_secrets
from app.sim.px4 import SimulatedPx4
from app.sim.scenario import ScenarioError, load_scenario
from app.mavlink.transport import udp_endpoint
from pipeline.params import ParamError

log = logging.getLogger(__name__)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m app vehicle", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="full_two_ugvs", help="built-in scenario name or TOML file")
    ap.add_argument("--connect", default=None, help="pymavlink URL (default: sim.px4.connection)")
    ap.add_argument("--config", default=None, help="config.toml to read")
    ap.add_argument("--seed", type=int, default=None, help="estimate noise seed (default: the scenario's)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config.toml key, e.g. sim.px4.com_of_loss_t_s=2")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many seconds of wall time")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    warn_command_line_secrets(args.overrides)

    try:
        config = load_config(args.config, args.overrides)
        scenario = load_scenario(args.scenario)
        url = args.connect or config.sim.px4.connection
        end = udp_endpoint(url)
        vehicle = SimulatedPx4(config, scenario, end, seed=scenario.seed if args.seed is None else args.seed)
    except (ParamError, ScenarioError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    log.info("simulated PX4 (sys %d) on %s, scenario %s, start %s", config.sim.px4.sys_id, url, scenario.name,
             list(scenario.uav.start))
    t0 = time.monotonic()
    mode, armed = None, None
    failures = 0
    try:
        while args.duration is None or time.monotonic() - t0 < args.duration:
            try:
                vehicle.step((time.monotonic() - t0) * config.sim.world.speed)
            except Exception:  # noqa: BLE001 - the vehicle flies on; the traceback says what to fix
                failures += 1
                log.exception("vehicle step failed (%d so far)", failures)
            if (vehicle.mode, vehicle.armed) != (mode, armed):
                mode, armed = vehicle.mode, vehicle.armed
                log.info("mode %s, %s", mode, "armed" if armed else "disarmed")
            time.sleep(0.002)
    except KeyboardInterrupt:
        pass
    finally:
        end.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
