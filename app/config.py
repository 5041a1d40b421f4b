"""config.toml: one documented file, checked at load, overridable with `--set section.key=value`.

Pipeline sections reuse the pipeline's own parameter dataclasses, so a value is declared once
(default, unit, range) and the console's live controls check it by the same rule.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.costmap import CostmapParams
from pipeline.exploration import ExplorationParams
from pipeline.localization import LocalizationParams
from pipeline.obstacles import ObstacleParams
from pipeline.params import ParamError, from_mapping, param, updated
from pipeline.survey import SurveyParams

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = ROOT / "config.toml"


@dataclass(frozen=True)
class ServerConfig:
    host: str = param("127.0.0.1", doc="address the web API listens on")
    port: int = param(8000, lo=1, hi=65535, doc="operator page and REST API")
    viser_port: int = param(8080, lo=1, hi=65535, doc="viser 3D view")
    token: str = param("", doc="bearer token for mutating routes off loopback (or UAVEXP_TOKEN)")


@dataclass(frozen=True)
class MavlinkConfig:
    connection: str = param("udpin:127.0.0.1:14540",
                            doc="ground link (pymavlink URL); PX4 SITL's offboard port is 14540")
    vehicle_connection: str = param("udpout:127.0.0.1:14540",
                                    doc="where the simulated vehicle sends (python -m app vehicle)")
    system_id: int = param(245, lo=1, hi=255, doc="our MAVLink system id")
    component_id: int = param(190, lo=0, hi=255, doc="our component id (MAV_COMP_ID_MISSIONPLANNER)")
    target_system: int = param(1, lo=1, hi=255, doc="vehicle system id")
    target_component: int = param(1, lo=0, hi=255, doc="vehicle autopilot component id")
    heartbeat_timeout_s: float = param(3.0, unit="s", lo=0.1, hi=60.0, doc="link declared lost")
    command_timeout_s: float = param(0.5, unit="s", lo=0.01, hi=10.0, doc="wait for COMMAND_ACK")
    command_retries: int = param(5, lo=0, hi=50, doc="retransmissions of an unacknowledged command")
    setpoint_rate_hz: float = param(20.0, unit="Hz", lo=2.5, hi=100.0,
                                    doc="offboard setpoint stream (PX4 needs > 2 Hz)")


@dataclass(frozen=True)
class CameraConfig:
    color_width: int = param(1280, unit="px", lo=64, hi=4096, doc="colour image width")
    color_height: int = param(720, unit="px", lo=48, hi=4096, doc="colour image height")
    color_hfov_deg: float = param(69.0, unit="deg", lo=10.0, hi=150.0, doc="colour horizontal FOV")
    color_rate_hz: float = param(30.0, unit="Hz", lo=0.1, hi=120.0, doc="colour frame rate")
    depth_width: int = param(848, unit="px", lo=32, hi=4096, doc="depth image width")
    depth_height: int = param(480, unit="px", lo=24, hi=4096, doc="depth image height")
    depth_hfov_deg: float = param(87.0, unit="deg", lo=10.0, hi=150.0, doc="depth horizontal FOV")
    depth_rate_hz: float = param(30.0, unit="Hz", lo=0.1, hi=120.0, doc="depth frame rate")


@dataclass(frozen=True)
class MissionConfig:
    explore: bool = param(True, doc="run the UGV exploration after the survey")
    uav_obstacles: bool = param(True, doc="feed the UAV obstacle cloud to the UGV costmaps")
    transport: str = param("udp", choices=("udp", "memory"),
                           doc="MAVLink transport; `python -m app mission` uses memory")


@dataclass(frozen=True)
class Px4Config:
    """The simulated PX4 multicopter: dynamics, battery and failsafe parameters (PX4 names)."""
    com_of_loss_t_s: float = param(1.0, unit="s", lo=0.1, hi=60.0,
                                   doc="COM_OF_LOSS_T: offboard setpoints lost after this")
    com_dl_loss_t_s: float = param(10.0, unit="s", lo=1.0, hi=300.0,
                                   doc="COM_DL_LOSS_T: no ground heartbeat for this is a data-link loss")


@dataclass(frozen=True)
class SimConfig:
    tick_s: float = param(0.005, unit="s", lo=0.001, hi=0.05, doc="fixed world step")
    speed: float = param(1.0, lo=0.1, hi=100.0, doc="console real-time factor (1x, 5x, 20x)")


SECTIONS: dict[str, type] = {
    "server": ServerConfig,
    "mavlink": MavlinkConfig,
    "uav": SurveyParams,
    "camera": CameraConfig,
    "localization": LocalizationParams,
    "obstacles": ObstacleParams,
    "mission": MissionConfig,
    "costmap": CostmapParams,
    "exploration": ExplorationParams,
    "px4": Px4Config,
    "sim": SimConfig,
}


@dataclass(frozen=True)
class Config:
    server: ServerConfig = ServerConfig()
    mavlink: MavlinkConfig = MavlinkConfig()
    uav: SurveyParams = SurveyParams()
    camera: CameraConfig = CameraConfig()
    localization: LocalizationParams = LocalizationParams()
    obstacles: ObstacleParams = ObstacleParams()
    mission: MissionConfig = MissionConfig()
    costmap: CostmapParams = CostmapParams()
    exploration: ExplorationParams = ExplorationParams()
    px4: Px4Config = Px4Config()
    sim: SimConfig = SimConfig()

    def with_changes(self, changes: dict[str, dict[str, Any]]) -> "Config":
        """A new checked Config with `{section: {key: value}}` applied; raises ParamError."""
        new = {}
        for section, values in changes.items():
            if section not in SECTIONS:
                raise ParamError(section, values, "unknown section; known: " + ", ".join(SECTIONS))
            if not isinstance(values, dict):
                raise ParamError(section, values, "must be a table of key = value")
            new[section] = updated(getattr(self, section), values, prefix=f"{section}.")
        return dataclasses.replace(self, **new)

    def as_dict(self) -> dict[str, dict[str, Any]]:
        return {name: dataclasses.asdict(getattr(self, name)) for name in SECTIONS}


def parse_override(text: str) -> tuple[str, str, Any]:
    """`section.key=value` with a TOML value (bare words are taken as strings)."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ParamError(text, text, "an override must look like section.key=value")
    path, raw = text.split("=", 1)
    section, key = path.strip().split(".", 1)
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, key, value


def load_config(path: str | Path | None = None, overrides: list[str] = ()) -> Config:
    """Read config.toml (or `path`), apply `--set` overrides, check every value."""
    path = Path(path) if path else DEFAULT_CONFIG
    try:
        data = tomllib.loads(path.read_text()) if path.exists() else {}
    except tomllib.TOMLDecodeError as exc:
        raise ParamError(str(path), "", f"is not valid TOML: {exc}") from None
    for text in overrides:
        section, key, value = parse_override(text)
        data.setdefault(section, {})
        if not isinstance(data[section], dict):
            raise ParamError(section, data[section], "must be a table of key = value")
        data[section][key] = value
    sections = {}
    for name, values in data.items():
        if name not in SECTIONS:
            raise ParamError(name, values, "unknown section; known: " + ", ".join(SECTIONS))
        if not isinstance(values, dict):
            raise ParamError(name, values, "must be a table of key = value")
        sections[name] = from_mapping(SECTIONS[name], values, prefix=f"{name}.")
    return Config(**sections)


def render_toml(config: Config | None = None) -> str:
    """config.toml text with every key, its unit, range and meaning (`python -m app config`)."""
    config = config or Config()
    lines = ["# UAV-assisted multi-UGV exploration: every parameter, its unit and allowed range.",
             "# Defaults follow the thesis (../shared/reference/thesis.txt) unless noted.",
             "# Regenerate with `python -m app config > config.toml`; override with --set section.key=value."]
    for name, cls in SECTIONS.items():
        lines += ["", f"[{name}]"]
        section = getattr(config, name)
        for f in dataclasses.fields(cls):
            m = f.metadata
            rng = ""
            if m.get("choices"):
                rng = " | ".join(str(c) for c in m["choices"])
            elif m.get("lo") is not None or m.get("hi") is not None:
                rng = f"[{m.get('lo', '')} .. {m.get('hi', '')}]".replace("None", "")
            unit = f" [{m['unit']}]" if m.get("unit") else ""
            comment = "; ".join(p for p in (m.get("doc", ""), rng) if p)
            lines.append(f"{f.name} = {_toml_value(getattr(section, f.name))}  #{unit} {comment}".rstrip())
    return "\n".join(lines) + "\n"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)
