"""config.toml: one documented file, checked at load, overridable with `--set section.key=value`.

Pipeline sections reuse the pipeline's own parameter dataclasses, so a value is declared once
(default, unit, range) and the console's live controls check it by the same rule.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import tomllib
from dataclasses import dataclass
from operator import attrgetter
from pathlib import Path
from typing import Any

from pipeline.costmap import CostmapParams
from pipeline.exploration import ExplorationParams
from pipeline.localization import LocalizationParams
from pipeline.occupancy import MappingParams
from pipeline.pose_fusion import FusionParams
from pipeline.planning import PlanningParams
from pipeline.relook import RelookParams
from pipeline.obstacles import ObstacleParams
from pipeline.params import MASK, ParamError, check_value, from_mapping, param, updated
from pipeline.survey import SurveyParams

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = ROOT / "config.toml"
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServerConfig:
    """The console's web API and 3D view: where they listen and who may use them."""
    host: str = param("127.0.0.1", doc="address the web API listens on")
    port: int = param(8000, lo=1, hi=65535, doc="operator page and REST API")
    viser_port: int = param(8080, lo=1, hi=65535, doc="viser 3D view")
    token: str = param("", secret=True,
                       doc="the operator's token, needed by every route, loopback too (or UAVEXP_TOKEN; empty: one "
                           "is generated into $XDG_RUNTIME_DIR/uavexp/token, 0600)")
    session_hours: float = param(12.0, unit="h", lo=0.01, hi=720.0,
                                 doc="how long the browser's session cookie (from the printed /?token= URL) lasts")
    tls_cert: str = param("", doc="PEM certificate: serve HTTPS (`python -m app cert` makes a self-signed one)")
    tls_key: str = param("", doc="PEM private key of tls_cert (keep it 0600)")
    allowed_origins: str = param("", doc="comma-separated browser origins allowed besides the console's own "
                                         "(e.g. https://ops.example.org)")
    allowed_hosts: str = param("", doc="comma-separated host names accepted in the Host header besides IP "
                                       "addresses and localhost (DNS rebinding guard)")
    param_sets_dir: str = param("", doc="where named segmentation parameter sets are saved, one JSON file each "
                                        "(empty: $XDG_DATA_HOME/uavexp/param_sets, or ~/.local/share/uavexp/param_sets)")


@dataclass(frozen=True)
class MavlinkConfig:
    """The ground link (app/mavlink/link.py): where the vehicle is and how we talk to it."""
    connection: str = param("udpin:127.0.0.1:14540",
                            doc="ground link (pymavlink URL); PX4 SITL's offboard port is 14540")
    baud: int = param(921600, unit="bit/s", lo=1200, hi=3000000,
                      doc="serial rate when `connection` is a device such as /dev/ttyACM0")
    system_id: int = param(245, lo=1, hi=255, doc="our MAVLink system id")
    component_id: int = param(190, lo=0, hi=255, doc="our component id (MAV_COMP_ID_MISSIONPLANNER)")
    target_system: int = param(1, lo=1, hi=255, doc="vehicle system id")
    target_component: int = param(1, lo=0, hi=255, doc="vehicle autopilot component id")
    heartbeat_timeout_s: float = param(3.0, unit="s", lo=0.1, hi=60.0,
                                       doc="link declared lost when nothing is heard from the vehicle for this")
    connect_timeout_s: float = param(30.0, unit="s", lo=0.5, hi=600.0,
                                     doc="a survey fails if no vehicle heartbeat arrives within this")
    gcs_heartbeat_hz: float = param(1.0, unit="Hz", lo=0.2, hi=10.0,
                                    doc="our HEARTBEAT rate (PX4's data-link-loss check watches it)")
    command_timeout_s: float = param(0.5, unit="s", lo=0.01, hi=10.0, doc="wait for COMMAND_ACK")
    command_retries: int = param(5, lo=0, hi=50, doc="retransmissions of an unacknowledged command")
    rejected_retry_s: float = param(1.0, unit="s", lo=0.05, hi=30.0,
                                    doc="wait before repeating a TEMPORARILY_REJECTED command")
    rejected_retries: int = param(10, lo=0, hi=100,
                                  doc="repeats of a TEMPORARILY_REJECTED command before giving up")
    setpoint_rate_hz: float = param(20.0, unit="Hz", lo=2.5, hi=100.0,
                                    doc="offboard setpoint stream (PX4 needs > 2 Hz)")
    offboard_warmup_s: float = param(1.5, unit="s", lo=1.05, hi=10.0,
                                     doc="setpoints streamed before asking for OFFBOARD (PX4 wants > 1 s)")
    setpoint_lead_m: float = param(0.3, unit="m", lo=0.02, hi=5.0,
                                   doc="how far the moving setpoint may run ahead of the vehicle on a lane")
    signing_key: str = param("", secret=True, doc="MAVLink 2 signing secret, both ends: 64 hex digits, or a passphrase "
                             "(its SHA-256, as QGroundControl and MAVProxy make it); empty: unsigned")
    signing_key_file: str = param("", doc="file whose first line is the signing key (used when signing_key is empty)")
    peer: str = param("", doc="udpin: accept the vehicle only from HOST:PORT (PX4 SITL sends from 127.0.0.1:14580); "
                      "empty: the first address that sends a signed HEARTBEAT from target_system, for good, or "
                      "unsigned the latest one to send a valid HEARTBEAT (the console warns)")
    max_speed_m_s: float = param(10.0, unit="m/s", lo=0.1, hi=100.0,
                                 doc="plausibility: a pose whose velocity or jump from the last is faster is dropped")
    max_time_jump_s: float = param(5.0, unit="s", lo=0.1, hi=3600.0,
                                   doc="plausibility: vehicle time may run ahead of ours by at most this")


@dataclass(frozen=True)
class CameraConfig:
    """The UAV's downward colour and depth camera as a deployment knows it: intrinsics, mount, and
    what the console shows of it (the simulated one's sensor models are [sim.camera])."""
    color_width: int = param(1280, unit="px", lo=64, hi=4096, doc="colour image width")
    color_height: int = param(720, unit="px", lo=48, hi=4096, doc="colour image height")
    color_hfov_deg: float = param(69.0, unit="deg", lo=10.0, hi=150.0, doc="colour horizontal FOV")
    color_offset_m: float = param(-0.015, unit="m", lo=-0.2, hi=0.2,
                                  doc="colour optical centre from the depth one along the image x (D435i: 15 mm)")
    depth_width: int = param(848, unit="px", lo=32, hi=4096, doc="depth image width")
    depth_height: int = param(480, unit="px", lo=24, hi=4096, doc="depth image height")
    depth_hfov_deg: float = param(87.0, unit="deg", lo=10.0, hi=150.0, doc="depth horizontal FOV")
    # the console's camera panel (app/web/camera.py): what the browser is sent, not what the pipeline sees
    preview_hz: float = param(5.0, unit="Hz", lo=0.2, hi=30.0,
                              doc="console camera stream: at most this many frames per second per viewer")
    preview_width_px: int = param(640, unit="px", lo=64, hi=1920,
                                  doc="console camera images scaled down to this width (never up)")
    preview_depth_min_m: float = param(0.8, unit="m", lo=0.0, hi=20.0,
                                       doc="console depth image: nearest depth of its colour scale (blue)")
    preview_depth_max_m: float = param(1.5, unit="m", lo=0.1, hi=20.0,
                                       doc="console depth image: farthest depth of its colour scale (red); "
                                           "0.8-1.5 m puts a 10 cm box on the floor 1.25 m down a seventh of the scale apart")
    mount_xyz_m: tuple[float, float, float] = param((0.05, 0.0, -0.06), unit="m", lo=-1.0, hi=1.0,
                                                    doc="depth optical centre in uav/base_link (x fwd, y left, z up)")

@dataclass(frozen=True)
class BackendConfig:
    """Where each device kind the mission uses comes from (app/backends/compose.py lists the parts and
    which combine); an empty part is the one `mission.backend` names."""
    clock: str = param("", doc="the mission's time: sim (the simulated world's), ros2 (/clock with ros2.use_sim_time, "
                               "else the system time) or wall; empty: mission.backend's")
    cameras: str = param("", doc="the UAV's colour and depth frames: sim or ros2 (realsense-ros topics, [ros2]); "
                                 "empty: mission.backend's")
    vehicle: str = param("", doc="the MAVLink transport to the UAV: sim (the simulated PX4, [sim.px4]) or mavlink "
                                 "(mavlink.connection: UDP, serial or TCP); empty: mission.backend's")
    ugvs: str = param("", doc="the ground robots: sim or ros2 (scan, odom and cmd_vel per namespace, [ros2]); "
                              "empty: mission.backend's")
    tick_s: float = param(0.01, unit="s", lo=0.001, hi=0.05,
                          doc="the mission's fixed step: the simulated world's tick, or what a real-time clock is waited for")


@dataclass(frozen=True)
class MissionConfig:
    """What the mission does, and the checks before it flies."""
    backend: str = param("sim", choices=("sim", "ros2"),
                         doc="shorthand for the [backend] parts left empty: sim, all of them the embedded simulator's; "
                             "ros2, the clock, cameras and UGVs on ROS 2 and the vehicle on mavlink.connection")
    explore: bool = param(True, doc="run the UGV exploration after the survey")
    uav_obstacles: bool = param(True, doc="feed the UAV obstacle cloud to the UGV costmaps")
    timesync: bool = param(True, doc="map frame stamps to vehicle time with MAVLink TIMESYNC (false: take "
                                     "them as vehicle time)")
    exploration_timeout_s: float = param(900.0, unit="s", lo=10.0, hi=36000.0,
                                         doc="simulated time after which exploration stops with frontiers left")
    headless_wait_s: float = param(180.0, unit="s", lo=5.0, hi=3600.0,
                                   doc="headless (no operator to end it): a mission whose UAV link waits this "
                                       "long of mission time in one phase (landing, someone else flying, "
                                       "taking OFFBOARD back, a command's answer) fails with why and lands")
    min_launch_battery_pct: float = param(30.0, unit="%", lo=0.0, hi=100.0,
                                          doc="preflight: the console launches a survey only with at least this charge")
    preflight_camera_s: float = param(2.0, unit="s", lo=0.2, hi=60.0,
                                      doc="preflight: colour and depth frames must have arrived within this")
    battery_reserve_pct: float = param(25.0, unit="%", lo=0.0, hi=90.0,
                                       doc="charge a survey sortie keeps at its landing (the way home, the landing, "
                                           "the estimate's error); never under PX4's BAT_LOW_THR + 5 %")
    hover_current_a: float = param(10.0, unit="A", lo=0.1, hi=200.0,
                                   doc="the airframe's current in the air: the nominal drain on PX4's BAT1_CAPACITY "
                                       "until a flight has measured it (10 A: a 1.2 kg 4S quadcopter hovering, "
                                       "as sim.px4.bat_hover_current_a; take yours from a flight log)")
    wall_margin_m: float = param(0.08, unit="m", lo=0.0, hi=1.0,
                                 doc="obstacle clusters mostly this close to the surveyed area's boundary (or "
                                     "beyond it), or to a structure seen taller than obstacles.max_height_m "
                                     "(an inner wall), are wall bases, counted apart from obstacles")


@dataclass(frozen=True)
class Ros2Config:
    """ROS 2 (rclpy): the robots' topics (TurtleBot3/nav2 and realsense-ros names) and the console's outputs."""
    domain_id: int = param(-1, lo=-1, hi=232, doc="ROS_DOMAIN_ID (-1: the environment's, else 0)")
    site: str = param("", doc="site file (TOML: survey area, UGV names and marker ids) for real robots; empty: the scenario's")
    scan_topic: str = param("scan", doc="per UGV, under its namespace: sensor_msgs/LaserScan")
    odom_topic: str = param("odom", doc="per UGV, under its namespace: nav_msgs/Odometry")
    cmd_vel_topic: str = param("cmd_vel", doc="per UGV, under its namespace: geometry_msgs/Twist or TwistStamped, "
                                               "the type the robot subscribes with")
    cmd_vel_stamped: bool = param(False, doc="the simulated robots (`app robots`) take geometry_msgs/TwistStamped "
                                             "(nav2 Jazzy and later); the console reads each robot's type")
    base_scan_xyz_m: tuple[float, float, float] = param((-0.032, 0.0, 0.172), unit="m", lo=-2.0, hi=2.0,
                                                        doc="the LiDAR in base_link (turtlebot3_burger.urdf's scan_joint)")
    color_topic: str = param("/camera/camera/color/image_raw", doc="sensor_msgs/Image, mono8, bgr8 or rgb8")
    color_info_topic: str = param("/camera/camera/color/camera_info", doc="sensor_msgs/CameraInfo")
    color_transport: str = param("auto", choices=("auto", "raw", "compressed"),
                                 doc="colour frames as sensor_msgs/Image on color_topic (raw) or CompressedImage on "
                                     "color_topic/compressed (realsense-ros's image_transport; JPEG, decoded here); "
                                     "auto: compressed once the graph has a publisher of it, else raw")
    jpeg_quality: int = param(95, lo=50, hi=100, doc="JPEG quality of the simulated robot side's (`app robots`) "
                                                     "compressed colour topic (image_transport's default 95)")
    depth_topic: str = param("/camera/camera/depth/image_rect_raw", doc="sensor_msgs/Image, 16UC1 [mm]")
    depth_info_topic: str = param("/camera/camera/depth/camera_info", doc="sensor_msgs/CameraInfo")
    use_sim_time: bool = param(True, doc="the mission clock is /clock (rosgraph_msgs/Clock), else the wall clock")
    topic_timeout_s: float = param(10.0, unit="s", lo=0.5, hi=600.0,
                                   doc="a subscribed topic still silent after this is reported, with its type")
    odom_timeout_s: float = param(5.0, unit="s", lo=0.1, hi=60.0,
                                  doc="a UGV whose odometry stops this long (wall time) is lost: stopped, no longer commanded")
    clock_timeout_s: float = param(5.0, unit="s", lo=0.5, hi=60.0,
                                   doc="a /clock silent this long (wall time) is continued on the wall clock, and reported")
    publish: bool = param(False, doc="publish /map, /uav/obstacles (and /marking), /NAME/initialpose and "
                                     "/uav/markers (always with the ros2 backend)")


@dataclass(frozen=True)
class RecordingConfig:
    """The console's mission recording (MCAP, written to disk as it is made; app/console.py)."""
    dir: str = param("", doc="where recordings are written, one file per mission, never overwritten nor deleted by "
                             "the console (empty: $XDG_DATA_HOME/uavexp/recordings, or ~/.local/share/uavexp/recordings)")
    max_mb: float = param(500.0, unit="MB", lo=1.0, hi=100000.0,
                          doc="a recording stops growing at this size (a 2-UGV mission at the default rates: ~5 MB)")
    max_total_mb: float = param(10000.0, unit="MB", lo=1.0, hi=100_000_000.0,
                                doc="disk budget: when the recordings (*.mcap) in `dir` reach this together, recording "
                                    "stops with the warning alarm recording_stopped; nothing is ever deleted")
    min_free_mb: float = param(500.0, unit="MB", lo=0.0, hi=100_000_000.0,
                               doc="recording stops (warning alarm recording_stopped) when the disk holding `dir` has "
                                   "less free space than this")
    max_duration_s: float = param(14400.0, unit="s", lo=10.0, hi=604800.0,
                                  doc="a recording stops after this much mission time (4 h: beyond any battery)")
    pose_hz: float = param(10.0, unit="Hz", lo=0.1, hi=100.0, doc="poses and transforms per mission second")
    cloud_hz: float = param(0.2, unit="Hz", lo=0.01, hi=10.0,
                            doc="obstacle cloud, when it changed, at most this often (it is the largest message)")
    grid_hz: float = param(0.5, unit="Hz", lo=0.01, hi=10.0, doc="merged map, when it changed, at most this often")
    image_hz: float = param(0.2, unit="Hz", lo=0.01, hi=30.0,
                            doc="colour and depth images (each a JPEG, compressed only at this rate), at most this often")
    image_width: int = param(640, unit="px", lo=32, hi=4096, doc="recorded images are scaled down to this width")
    jpeg_quality: int = param(75, lo=10, hi=100, doc="JPEG quality of the recorded images")
    depth_range_m: float = param(3.0, unit="m", lo=0.1, hi=50.0,
                                 doc="the depth image's colour map spans 0 to this distance")
    scan_hz: float = param(1.0, unit="Hz", lo=0.01, hi=50.0, doc="each UGV's LaserScan, at most this often")
    path_hz: float = param(0.5, unit="Hz", lo=0.01, hi=10.0,
                           doc="the UAV's flown path and the UGVs' plans, when they changed, at most this often")
    # the whole path goes in each /uav/path message (Foxglove draws the newest one): unbounded, a
    # 100 x 100 m survey's 9000 positions made each message 0.9 MB and the file grow with the square of time
    path_max_points: int = param(1000, lo=2, hi=100000,
                                 doc="the UAV's flown path is recorded with at most about this many points (a longer one thinned evenly)")

    def rates(self) -> dict[str, float]:
        """The per-kind rates both recordings (MCAP and rosbag2) take, as keyword arguments."""
        return {"pose_hz": self.pose_hz, "cloud_hz": self.cloud_hz, "grid_hz": self.grid_hz,
                "scan_hz": self.scan_hz, "path_hz": self.path_hz}


@dataclass(frozen=True)
class FoxgloveConfig:
    """The console's live Foxglove WebSocket server (app/web/foxglove_live.py), on loopback only:
    the recording's topics live, the obstacle segmentation thresholds as parameters."""
    # off by default: the Foxglove protocol has no token and the SDK's server checks no Origin, so
    # while it runs any process or browser page on this machine can read the topics and set the
    # thresholds (the console's own routes refuse other origins)
    port: int = param(0, lo=0, hi=65535,
                      doc="Foxglove WebSocket port on 127.0.0.1 (ws://127.0.0.1:PORT in Foxglove or Lichtblick, e.g. "
                          "8765); 0: off. No token or Origin check: turn it on only on a machine you trust")
    writable: bool = param(False, doc="Foxglove clients may set the [obstacles] thresholds (never when the console "
                                      "listens beyond loopback); off: read-only, as any local process can connect")


@dataclass(frozen=True)
class Px4Config:
    """The simulated PX4 multicopter (app/sim/px4.py): failsafes, dynamics, battery, estimator.

    Field names follow the PX4 parameter they model (COM_OF_LOSS_T -> com_of_loss_t_s, ...).
    """
    transport: str = param("memory", choices=("udp", "memory"),
                           doc="the in-process simulated PX4 speaks MAVLink to the ground link in memory or over loopback UDP")
    connection: str = param("udpout:127.0.0.1:14540",
                            doc="where the simulated vehicle sends (python -m app vehicle)")
    sys_id: int = param(1, lo=1, hi=255, doc="MAV_SYS_ID: the vehicle's MAVLink system id")
    comp_id: int = param(1, lo=1, hi=255, doc="the autopilot's component id (MAV_COMP_ID_AUTOPILOT1)")
    com_of_loss_t_s: float = param(1.0, unit="s", lo=0.1, hi=60.0,
                                   doc="COM_OF_LOSS_T: offboard setpoints lost after this")
    com_obl_rc_act: str = param("land", choices=("hold", "land", "return"),
                                doc="COM_OBL_RC_ACT: action after offboard loss (after the COM_FAIL_ACT_T hold)")
    com_fail_act_t_s: float = param(5.0, unit="s", lo=0.0, hi=25.0,
                                    doc="COM_FAIL_ACT_T: hold this long before a failsafe action")
    com_dl_loss_t_s: float = param(10.0, unit="s", lo=1.0, hi=300.0,
                                   doc="COM_DL_LOSS_T: no ground heartbeat for this is a data-link loss")
    nav_dll_act: str = param("return", choices=("disabled", "hold", "return", "land"),
                             doc="NAV_DLL_ACT: action on data-link loss")
    com_low_bat_act: str = param("return", choices=("warning", "return", "land"),
                                 doc="COM_LOW_BAT_ACT: action at BAT_LOW_THR (BAT_CRIT_THR always lands)")
    bat_low_thr: float = param(0.15, lo=0.05, hi=0.5, doc="BAT_LOW_THR: low battery (fraction)")
    bat_crit_thr: float = param(0.07, lo=0.02, hi=0.5, doc="BAT_CRIT_THR: critical battery (fraction)")
    bat_capacity_mah: float = param(3000.0, unit="mAh", lo=100.0, hi=50000.0, doc="BAT1_CAPACITY")
    bat_n_cells: int = param(4, lo=1, hi=14, doc="BAT1_N_CELLS: cells in series")
    bat_hover_current_a: float = param(10.0, unit="A", lo=0.0, hi=200.0,
                                       doc="current drawn while armed (hover); sets the drain")
    bat_initial_pct: float = param(100.0, unit="%", lo=1.0, hi=100.0, doc="charge at boot")
    battery_swap_s: float = param(60.0, unit="s", lo=0.0, hi=3600.0,
                                  doc="a battery swap: once the vehicle has flown and stood disarmed on the ground "
                                      "this long, its pack is full again (100 %); 0: never")
    mpc_xy_vel_max: float = param(2.0, unit="m/s", lo=0.1, hi=20.0, doc="MPC_XY_VEL_MAX")
    mpc_acc_hor: float = param(2.0, unit="m/s^2", lo=0.1, hi=15.0, doc="MPC_ACC_HOR")
    mpc_xy_p: float = param(0.95, unit="1/s", lo=0.1, hi=5.0, doc="MPC_XY_P: position gain")
    mpc_z_p: float = param(1.0, unit="1/s", lo=0.1, hi=5.0, doc="MPC_Z_P: altitude gain")
    mpc_z_vel_max_up: float = param(1.0, unit="m/s", lo=0.1, hi=8.0, doc="MPC_Z_VEL_MAX_UP")
    mpc_z_vel_max_dn: float = param(0.75, unit="m/s", lo=0.1, hi=4.0, doc="MPC_Z_VEL_MAX_DN")
    mpc_acc_vert: float = param(2.0, unit="m/s^2", lo=0.1, hi=15.0, doc="MPC_ACC_UP_MAX / MPC_ACC_DOWN_MAX")
    mpc_land_speed: float = param(0.5, unit="m/s", lo=0.1, hi=2.0, doc="MPC_LAND_SPEED")
    mpc_yawrauto_max_dps: float = param(45.0, unit="deg/s", lo=5.0, hi=360.0, doc="MPC_YAWRAUTO_MAX")
    mis_takeoff_alt: float = param(1.25, unit="m", lo=0.3, hi=10.0,
                                   doc="MIS_TAKEOFF_ALT: NAV_TAKEOFF height when param7 is NaN")
    rtl_return_alt: float = param(1.25, unit="m", lo=0.3, hi=120.0,
                                  doc="RTL_RETURN_ALT: return height above home (kept when flying higher)")
    mpc_xy_cruise: float = param(1.0, unit="m/s", lo=0.1, hi=20.0,
                                 doc="MPC_XY_CRUISE: horizontal speed in mission and return")
    nav_acc_rad: float = param(0.1, unit="m", lo=0.01, hi=10.0,
                               doc="NAV_ACC_RAD: mission waypoint reached within this (unless the item says)")
    origin_lat_deg: float = param(47.397742, unit="deg", lo=-90.0, hi=90.0,
                                  doc="EKF2 origin latitude at the map origin (PX4 SITL's default)")
    origin_lon_deg: float = param(8.545594, unit="deg", lo=-180.0, hi=180.0, doc="EKF2 origin longitude")
    origin_alt_m: float = param(488.0, unit="m", lo=-500.0, hi=9000.0, doc="EKF2 origin altitude (AMSL)")
    com_disarm_land_s: float = param(2.0, unit="s", lo=0.1, hi=20.0, doc="COM_DISARM_LAND: auto-disarm after landing")
    com_disarm_prflt_s: float = param(10.0, unit="s", lo=1.0, hi=60.0,
                                      doc="COM_DISARM_PRFLT: auto-disarm when armed but not taking off")
    ekf_init_s: float = param(1.0, unit="s", lo=0.0, hi=60.0,
                              doc="EKF2 has no position estimate (arming refused) until this after boot")
    preflight_s: float = param(0.0, unit="s", lo=0.0, hi=60.0,
                               doc="preflight checks (sensor warm-up) fail until this after boot: arming is rejected")
    est_pos_noise_m: float = param(0.002, unit="m", lo=0.0, hi=0.5, doc="position estimate noise (1 sigma)")
    est_att_noise_deg: float = param(0.2, unit="deg", lo=0.0, hi=10.0, doc="attitude estimate noise (1 sigma)")
    # the estimate's constant errors, drawn once per run from its seed (app/sim/px4.py): a mocap
    # rigid body defined a little off the body axes, a VIO's gravity and origin alignment
    est_att_bias_sigma_deg: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0), unit="deg", lo=0.0, hi=10.0,
        doc="attitude estimate bias, 1 sigma per axis (roll, pitch, yaw), drawn once per run from its seed")
    est_pos_bias_sigma_m: float = param(0.0, unit="m", lo=0.0, hi=1.0,
                                        doc="position estimate bias, 1 sigma per axis, drawn once per run from its seed")
    est_lag_s: float = param(0.02, unit="s", lo=0.0, hi=1.0, doc="EKF output lag behind the true state")
    telemetry_rate_hz: float = param(50.0, unit="Hz", lo=30.0, hi=250.0,
                                     doc="LOCAL_POSITION_NED and ATTITUDE rate")
    tilt_tau_s: float = param(0.08, unit="s", lo=0.005, hi=1.0, doc="attitude response time constant")

    def __post_init__(self):
        if self.bat_crit_thr >= self.bat_low_thr:
            raise ParamError("sim.px4.bat_crit_thr", self.bat_crit_thr,
                             f"must be below sim.px4.bat_low_thr = {self.bat_low_thr}")


@dataclass(frozen=True)
class SimCameraConfig:
    """The simulated D435i (app/sim/camera.py): rates, noise, latency, the host clock, the true mount, intrinsics and marker errors."""
    color_rate_hz: float = param(30.0, unit="Hz", lo=0.1, hi=120.0, doc="colour frame rate")
    color_bgr: bool = param(False, doc="colour frames as BGR (H, W, 3) instead of grayscale (H, W)")
    color_shading_scale: int = param(3, lo=1, hi=8,
                                     doc="shade the scene at 1/this resolution, markers always at full (1: all full)")
    color_blur_px: float = param(0.8, unit="px", lo=0.0, hi=10.0, doc="optical blur (Gaussian sigma)")
    color_read_noise: float = param(2.0, unit="DN", lo=0.0, hi=50.0, doc="sensor read noise (sigma)")
    color_shot_noise: float = param(0.05, unit="DN", lo=0.0, hi=5.0,
                                    doc="shot noise: variance grows by this per DN of signal")
    color_exposure: float = param(0.9, lo=0.05, hi=4.0, doc="exposure gain (1: white paper at full scale)")
    color_exposure_sd: float = param(0.04, lo=0.0, hi=0.5, doc="auto-exposure jitter per frame (relative sigma)")
    color_latency_s: float = param(0.40, unit="s", lo=0.0, hi=5.0,
                                   doc="mean capture-to-ground-station delay of a colour frame")
    color_latency_jitter_s: float = param(0.08, unit="s", lo=0.0, hi=2.0, doc="per-frame sigma of that delay")
    color_latency_wander: float = param(0.4, lo=0.0, hi=2.0,
                                        doc="slow log-normal wander of that delay (sigma; periods 20-120 s)")
    clock_offset_s: float = param(0.0, unit="s", lo=-1.0, hi=1.0,
                                  doc="camera host clock minus PX4's time_boot (frame stamps are on the host clock)")
    clock_drift_ppm: float = param(0.0, unit="ppm", lo=-500.0, hi=500.0, doc="camera host clock drift")
    clock_jitter_ms: float = param(0.0, unit="ms", lo=0.0, hi=50.0, doc="frame stamp jitter (1 sigma, seeded)")
    depth_rate_hz: float = param(30.0, unit="Hz", lo=0.1, hi=120.0, doc="depth frame rate")
    depth_subpixel: float = param(0.06, unit="px", lo=0.0, hi=1.0,
                                  doc="stereo subpixel error s of a good match: RMS = Z^2 s / (f_px B)")
    depth_baseline_m: float = param(0.05, unit="m", lo=0.01, hi=0.5, doc="stereo baseline B")
    depth_correlated: float = param(0.2, lo=0.0, hi=1.0,
                                    doc="share of the depth noise variance that is spatially correlated")
    depth_correlated_px: float = param(24.0, unit="px", lo=2.0, hi=500.0,
                                       doc="size of the correlated noise blobs")
    depth_outlier: float = param(0.003, lo=0.0, hi=0.5,
                                 doc="share of pixels whose stereo match is poor (their noise is depth_outlier_scale larger)")
    depth_outlier_scale: float = param(2.5, lo=1.0, hi=20.0, doc="noise RMS of a poor match over a good one")
    depth_window_px: int = param(7, unit="px", lo=1, hi=15,
                                 doc="stereo matching window: true depth averaged over it, edges kept (1: none)")
    depth_quantum_m: float = param(0.001, unit="m", lo=0.0, hi=0.05, doc="depth quantisation (0: none)")
    depth_dropout: float = param(0.01, lo=0.0, hi=0.9, doc="fraction of pixels randomly invalid (0)")
    depth_edge_m: float = param(0.03, unit="m", lo=0.001, hi=1.0,
                                doc="depth jump to a neighbour that makes an edge pixel")
    depth_edge_dropout: float = param(0.5, lo=0.0, hi=1.0, doc="share of edge pixels invalid")
    depth_max_incidence_deg: float = param(80.0, unit="deg", lo=10.0, hi=90.0,
                                           doc="surfaces seen more obliquely than this are invalid")
    depth_min_m: float = param(0.2, unit="m", lo=0.0, hi=5.0, doc="minimum valid depth (Z)")
    depth_max_m: float = param(6.0, unit="m", lo=0.5, hi=50.0, doc="maximum valid depth (Z)")
    depth_latency_s: float = param(0.25, unit="s", lo=0.0, hi=5.0,
                                   doc="mean capture-to-ground-station delay of a depth frame")
    depth_latency_jitter_s: float = param(0.08, unit="s", lo=0.0, hi=2.0, doc="per-frame sigma of that delay")
    depth_latency_wander: float = param(0.3, lo=0.0, hi=2.0,
                                        doc="slow log-normal wander of that delay (sigma; periods 20-120 s)")
    mount_error_deg: tuple[float, float, float] = param((0.0, 0.0, 0.0), unit="deg", lo=-10.0, hi=10.0,
                                                        doc="true mount minus nominal: roll, pitch, yaw [body x y z]")
    # drawn per run (app/sim/realism.py), added to the fixed error above: a bracket's tolerance is
    # known only as a spread, and benches over seeds should sample it
    mount_error_sigma_deg: float = param(0.0, unit="deg", lo=0.0, hi=10.0,
                                         doc="mount error drawn per run from its seed: 1 sigma per axis, on top of mount_error_deg")
    focal_error_pct: float = param(0.0, unit="%", lo=0.0, hi=10.0,
                                   doc="true focal length minus the camera_info's, 1 sigma, drawn per run and camera")
    principal_point_error_px: float = param(0.0, unit="px", lo=0.0, hi=50.0,
                                            doc="true principal point minus the camera_info's, 1 sigma per axis, "
                                                "drawn per run and camera")
    marker_size_error_pct: float = param(0.0, unit="%", lo=0.0, hi=20.0,
                                         doc="printed marker side minus localization.marker_size_m, 1 sigma, "
                                             "drawn per run and marker")
    render_tile_px: int = param(4, unit="px", lo=1, hi=32,
                                doc="ray-cast tile: corners cast, planar tiles filled exactly (1: every pixel)")
    color_process_hz: float = param(5.0, unit="Hz", lo=0.5, hi=120.0,
                                    doc="colour frames the mission processes per simulated second (the camera "
                                        "runs at color_rate_hz and renders only these)")
    depth_process_hz: float = param(1.0, unit="Hz", lo=0.2, hi=120.0,
                                    doc="depth frames the mission processes per simulated second (the camera "
                                        "runs at depth_rate_hz and renders only these)")
    # a test knob: colour frames lost on the way (a loaded machine, DDS best effort), so that a survey
    # ends short of marker readings; the mission only sees fewer frames
    drop_color_frames: float = param(0.0, lo=0.0, hi=1.0,
                                     doc="share of colour frames lost before they reach the mission (seeded per "
                                         "frame; 0: none)")
    drop_color_until_s: float = param(0.0, unit="s", lo=0.0, hi=1e6,
                                      doc="colour frames are lost only before this simulated time (0: all run long)")
    # a frame renders at capture and is needed only at delivery (its latency later), so worker
    # processes render it while the simulation steps on: the same bits, on another core. Off by
    # default: on 2 cores it gains 1.1 to 1.2x at load 2 and loses up to 0.76x on some scenarios
    # (README, Benchmarks)
    render_workers: int = param(0, lo=0, hi=4,
                                doc="processes that render the camera frames beside the simulation, each frame between "
                                    "its capture and its delivery (0: in process; frames identical either way)")


@dataclass(frozen=True)
class SimUgvConfig:
    """The simulated TurtleBot3 Burgers (app/sim/ugv.py, app/sim/lidar.py): LiDAR, wheel odometry, drive."""
    lidar_rate_hz: float = param(5.0, unit="Hz", lo=0.1, hi=50.0, doc="LDS-01 scan rate")
    lidar_beams: int = param(360, lo=8, hi=7200, doc="beams per scan over 360 deg")
    lidar_range_min_m: float = param(0.12, unit="m", lo=0.0, hi=1.0, doc="closest return")
    lidar_range_max_m: float = param(3.5, unit="m", lo=0.5, hi=100.0, doc="farthest return")
    lidar_noise_m: float = param(0.01, unit="m", lo=0.0, hi=0.2, doc="range noise (sigma)")
    lidar_dropout: float = param(0.005, lo=0.0, hi=0.9, doc="fraction of beams with no return (NaN: REP-117's "
                                                            "no measurement)")
    lidar_height_m: float = param(0.17, unit="m", lo=0.02, hi=1.0, doc="scan plane above the floor")
    lidar_x_m: float = param(-0.032, unit="m", lo=-0.5, hi=0.5,
                             doc="scanner centre along base_link x (turtlebot3_burger.urdf's scan_joint)")
    odom_rate_hz: float = param(30.0, unit="Hz", lo=1.0, hi=200.0, doc="wheel odometry rate")
    odom_scale_sd: float = param(0.01, lo=0.0, hi=0.2,
                                 doc="per-robot wheel-radius error (sigma, relative) scaling distance")
    odom_yaw_scale_sd: float = param(0.02, lo=0.0, hi=0.2,
                                     doc="per-robot wheel-base error (sigma, relative) scaling turns")
    odom_yaw_drift_deg_s: float = param(0.1, unit="deg/s", lo=0.0, hi=10.0,
                                        doc="per-robot gyro-like heading bias while moving (sigma)")
    odom_noise: float = param(0.01, lo=0.0, hi=0.5,
                              doc="random-walk noise: relative sigma per metre / radian travelled")
    odom_slip_sd: float = param(0.0, lo=0.0, hi=0.5,
                                doc="wheel slip: the share of wheel travel lost, |N(0, this)| drawn anew every "
                                    "odom_slip_length_m driven (odometry over-reports distance)")
    odom_slip_length_m: float = param(0.5, unit="m", lo=0.01, hi=100.0,
                                      doc="distance over which one wheel-slip draw holds (a patch of floor)")
    ugv_max_v_mps: float = param(0.22, unit="m/s", lo=0.01, hi=2.0, doc="TurtleBot3 Burger top speed")
    ugv_max_w_rad_s: float = param(2.84, unit="rad/s", lo=0.1, hi=10.0, doc="top turn rate")
    ugv_accel_mps2: float = param(1.0, unit="m/s^2", lo=0.05, hi=10.0, doc="linear acceleration limit")
    ugv_ang_accel_rad_s2: float = param(4.0, unit="rad/s^2", lo=0.1, hi=50.0, doc="angular acceleration limit")
    ugv_brake_mps2: float = param(3.0, unit="m/s^2", lo=0.05, hi=20.0,
                                  doc="deceleration on a stop (abort, emergency stop): 0.22 m/s to rest in 8 mm")
    ugv_brake_rad_s2: float = param(12.0, unit="rad/s^2", lo=0.1, hi=100.0, doc="angular deceleration on a stop")
    cmd_timeout_s: float = param(0.5, unit="s", lo=0.05, hi=60.0,
                                 doc="no cmd_vel for this long: the robot stops (TurtleBot3 firmware, 0.5 s)")


@dataclass(frozen=True)
class SimWorldConfig:
    """The embedded simulator's world: its pace on the console and the bounds of a scenario file (app/sim/scenario.py)."""
    realism: str = param("ideal", choices=("ideal", "lab", "field"),
                         doc="preset of the simulated errors (REALISM in app/config.py); keys set beside it win (in a "
                             "file, a value other than its default; on --set, any): "
                             "ideal = the thesis-calibrated sensors, mount and estimates exact; lab = a "
                             "motion-capture lab; field = VIO outdoors-like, heavier UGV drift")
    speed: float = param(1.0, lo=0.1, hi=100.0, doc="console real-time factor (1x, 5x, 20x)")
    scenario_max_bytes: int = param(1_000_000, unit="B", lo=1000, hi=100_000_000,
                                    doc="largest scenario file (a page of text; 1 MB is thousands of objects)")
    scenario_max_ugvs: int = param(32, lo=1, hi=1000, doc="UGVs per scenario (one navigation stack each in one process)")
    scenario_max_obstacles: int = param(2000, lo=0, hi=1_000_000,
                                        doc="obstacles per scenario (each a mesh in the ray-casting scene)")
    scenario_max_walls: int = param(500, lo=0, hi=100_000, doc="interior walls per scenario (each a mesh; rooms need tens)")



@dataclass(frozen=True)
class SimConfig:
    """The embedded simulator's models, [sim.*]: nothing here matters to a real deployment, and only
    app/sim, its backend (app/backends/sim.py) and the evaluation read it."""
    world: SimWorldConfig = SimWorldConfig()
    camera: SimCameraConfig = SimCameraConfig()
    px4: Px4Config = Px4Config()
    ugv: SimUgvConfig = SimUgvConfig()


# `sim.world.realism`: a consistent set of the simulated errors. Each value is an order of
# magnitude an operator meets, not a measurement of one device:
# - camera mount: a printed or machined bracket on a multicopter frame is off by tenths of a
#   degree to a degree per axis (issue 24; 0.5 deg at 1.25 m moves a sighting 1.1 cm);
# - intrinsics: a D435i's factory calibration, or an OpenCV checkerboard calibration, leaves the
#   focal length within about half a percent and the principal point within a few pixels;
# - marker: a printer's "fit to page" or a laser printer's scaling moves a 10 cm side by 0.5 to 2 mm;
# - UAV estimate: motion capture (the thesis's lab) defines the rigid body to a few tenths of a
#   degree and a few millimetres; a VIO's gravity alignment is off by about a degree and its
#   origin drifts by centimetres over a flight;
# - UGV odometry: the lab floor is the default (a TurtleBot3 on linoleum); the field's carpet, dust
#   and ramps triple the wheel errors, add slip and a gyro bias of half a degree per second.
# "ideal" is every key at its default (today's simulator, calibrated to the thesis's figures).
_REALISM_SET: dict[str, dict[str, dict[str, Any]]] = {
    "lab": {"sim.camera": {"mount_error_sigma_deg": 0.5, "focal_error_pct": 0.5, "principal_point_error_px": 2.0,
                           "marker_size_error_pct": 0.5},
            "sim.px4": {"est_att_bias_sigma_deg": (0.3, 0.3, 0.3), "est_pos_bias_sigma_m": 0.003}},
    "field": {"sim.camera": {"mount_error_sigma_deg": 1.0, "focal_error_pct": 1.0, "principal_point_error_px": 5.0,
                             "marker_size_error_pct": 2.0},
              "sim.px4": {"est_att_bias_sigma_deg": (1.0, 1.0, 2.0), "est_pos_bias_sigma_m": 0.03,
                          "est_pos_noise_m": 0.01, "est_att_noise_deg": 0.5},
              "sim.ugv": {"odom_scale_sd": 0.03, "odom_yaw_scale_sd": 0.05, "odom_yaw_drift_deg_s": 0.5,
                          "odom_noise": 0.03, "odom_slip_sd": 0.05}},
}
_SIM_SECTIONS = {"sim.camera": SimCameraConfig, "sim.px4": Px4Config, "sim.ugv": SimUgvConfig}


def _ideal() -> dict[str, dict[str, Any]]:
    """Every key a preset sets, at its default: choosing "ideal" undoes "lab" or "field"."""
    out: dict[str, dict[str, Any]] = {}
    for preset in _REALISM_SET.values():
        for section, values in preset.items():
            fields = {f.name: f.default for f in dataclasses.fields(_SIM_SECTIONS[section])}
            out.setdefault(section, {}).update({k: fields[k] for k in values})
    return out


REALISM: dict[str, dict[str, dict[str, Any]]] = {"ideal": _ideal(), **_REALISM_SET}


def _without_preset_defaults(changes: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """A file's keys minus those a preset sets that hold their default: config.toml lists every key
    at its default, and those lines must not outvote the file's own `realism`."""
    out = {section: dict(values) for section, values in changes.items()}
    for section, values in REALISM["ideal"].items():
        given = out.get(section, {})
        for key, default in values.items():
            value = given.get(key)
            if value == default or (isinstance(value, list) and tuple(value) == default):
                del given[key]
    return out


def _with_realism(changes: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """`changes` over the preset they name in sim.world.realism, if any: a key set explicitly wins."""
    world = changes.get("sim.world", {})
    if "realism" not in world:
        return changes
    field = next(f for f in dataclasses.fields(SimWorldConfig) if f.name == "realism")
    name = check_value("sim.world.realism", world["realism"], field, SimWorldConfig)
    out = {section: dict(values) for section, values in changes.items()}
    for section, values in REALISM[name].items():
        out[section] = {**values, **out.get(section, {})}
    return out


SECTIONS: dict[str, type] = {  # in the order config.toml lists them; a dotted name is a table in a table
    "server": ServerConfig,
    "mavlink": MavlinkConfig,
    "uav": SurveyParams,
    "relook": RelookParams,
    "camera": CameraConfig,
    "localization": LocalizationParams,
    "obstacles": ObstacleParams,
    "mission": MissionConfig,
    "backend": BackendConfig,
    "recording": RecordingConfig,
    "foxglove": FoxgloveConfig,
    "mapping": MappingParams,
    "fusion": FusionParams,
    "costmap": CostmapParams,
    "planning": PlanningParams,
    "exploration": ExplorationParams,
    "ros2": Ros2Config,
    "sim.world": SimWorldConfig,
    "sim.camera": SimCameraConfig,
    "sim.px4": Px4Config,
    "sim.ugv": SimUgvConfig,
}


def _moved(old: str, new: str, cls: type, keys: tuple[str, ...] = ()) -> dict[str, str]:
    """`old.KEY` -> `new.KEY` for `keys` (default: every field of `cls`)."""
    return {f"{old}.{k}": f"{new}.{k}" for k in keys or [f.name for f in dataclasses.fields(cls)]}


# the simulator's keys once sat among the mission's: an operator's config.toml, --set or saved
# change with an old name still works, with a warning naming the new one
RENAMED: dict[str, str] = {
    **_moved("camera", "sim.camera", SimCameraConfig,
             tuple(f.name for f in dataclasses.fields(SimCameraConfig) if not f.name.endswith("_process_hz"))),
    **_moved("mission", "sim.camera", SimCameraConfig, ("color_process_hz", "depth_process_hz")),
    **_moved("px4", "sim.px4", Px4Config, tuple(f.name for f in dataclasses.fields(Px4Config)
                                                 if f.name not in ("transport", "connection"))),
    "mission.transport": "sim.px4.transport",
    "mavlink.vehicle_connection": "sim.px4.connection",
    **_moved("sim", "sim.ugv", SimUgvConfig),
    **_moved("sim", "sim.world", SimWorldConfig, tuple(f.name for f in dataclasses.fields(SimWorldConfig)
                                                       if f.name != "realism")),  # new, never under [sim]
    "sim.tick_s": "backend.tick_s",
}


def _renamed(changes: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """`{section: {key: value}}` with every old name moved to its new place (said once per key)."""
    out: dict[str, dict[str, Any]] = {}
    for section, values in changes.items():
        if not isinstance(values, dict):
            raise ParamError(section, values, "must be a table of key = value")
        for key, value in values.items():
            new = RENAMED.get(f"{section}.{key}")
            if new is None:
                out.setdefault(section, {})[key] = value
                continue
            _warn_renamed(f"{section}.{key}", new)
            new_section, _, new_key = new.rpartition(".")
            out.setdefault(new_section, {})[new_key] = value
    return out


_warned: set[str] = set()


def _warn_renamed(old: str, new: str) -> None:
    if old not in _warned:
        _warned.add(old)
        log.warning("config: %s is now %s (the old name still works; rename it)", old, new)


def _flattened(data: dict[str, Any]) -> dict[str, Any]:
    """Parsed TOML with each table of tables (`[sim.camera]`) under its dotted section name; the keys
    such a parent holds itself (an old `[sim] tick_s`) stay under the parent's name."""
    out: dict[str, Any] = {}
    for name, values in data.items():
        if not (isinstance(values, dict) and any(s.startswith(name + ".") for s in SECTIONS)):
            out[name] = values
            continue
        for key, value in values.items():
            if isinstance(value, dict) and f"{name}.{key}" in SECTIONS:
                out[f"{name}.{key}"] = value
            else:
                out.setdefault(name, {})[key] = value
    return out


def _checked_names(changes: dict[str, Any]) -> None:
    for section, values in changes.items():
        if section in SECTIONS:
            continue
        tables = [s for s in SECTIONS if s.startswith(section + ".")]
        if tables:  # an old key of a parent that now holds only tables, unknown to the rename table
            key = next(iter(values))
            raise ParamError(f"{section}.{key}", values[key],
                             f"unknown key: [{section}] holds only the tables " + ", ".join(tables))
        raise ParamError(section, values, "unknown section; known: " + ", ".join(SECTIONS))


def _replaced(obj: Any, path: str, value: Any) -> Any:
    """`obj` with the (dotted) attribute `path` replaced by `value` (frozen dataclasses all the way)."""
    head, _, rest = path.partition(".")
    return dataclasses.replace(obj, **{head: _replaced(getattr(obj, head), rest, value) if rest else value})


@dataclass(frozen=True)
class Config:
    server: ServerConfig = ServerConfig()
    mavlink: MavlinkConfig = MavlinkConfig()
    uav: SurveyParams = SurveyParams()
    relook: RelookParams = RelookParams()
    camera: CameraConfig = CameraConfig()
    localization: LocalizationParams = LocalizationParams()
    obstacles: ObstacleParams = ObstacleParams()
    mission: MissionConfig = MissionConfig()
    backend: BackendConfig = BackendConfig()
    recording: RecordingConfig = RecordingConfig()
    foxglove: FoxgloveConfig = FoxgloveConfig()
    mapping: MappingParams = MappingParams()
    fusion: FusionParams = FusionParams()
    costmap: CostmapParams = CostmapParams()
    planning: PlanningParams = PlanningParams()
    exploration: ExplorationParams = ExplorationParams()
    ros2: Ros2Config = Ros2Config()
    sim: SimConfig = SimConfig()

    def section(self, name: str) -> Any:
        """The section `name` of SECTIONS (`sim.camera`: self.sim.camera)."""
        return attrgetter(name)(self)

    def with_changes(self, changes: dict[str, dict[str, Any]]) -> "Config":
        """A new checked Config with `{section: {key: value}}` applied (old names too); raises ParamError."""
        changes = _renamed(changes)
        _checked_names(changes)
        changes = _with_realism(changes)
        new = self
        for section, values in changes.items():
            new = _replaced(new, section, updated(self.section(section), values, prefix=f"{section}."))
        return new

    def as_dict(self) -> dict[str, dict[str, Any]]:
        return {name: dataclasses.asdict(self.section(name)) for name in SECTIONS}

    def shown(self) -> dict[str, dict[str, Any]]:
        """as_dict with the secrets masked: what any response, report or log may hold."""
        values = self.as_dict()
        for name, cls in SECTIONS.items():
            for f in dataclasses.fields(cls):
                if f.metadata.get("secret") and values[name][f.name]:
                    values[name][f.name] = MASK
        return values


def user_data_dir() -> Path:
    """Where the console keeps what is the operator's across runs (recordings, parameter sets)."""
    return Path(os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share") / "uavexp"


def parse_override(text: str) -> tuple[str, str, Any]:
    """`section.key=value` with a TOML value (bare words are taken as strings)."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ParamError(text, text, "an override must look like section.key=value")
    path, raw = text.split("=", 1)
    section, _, key = path.strip().rpartition(".")  # `sim.camera.color_blur_px`: the last name is the key
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, key, value


# where each secret belongs instead of a command line, which every user of the machine reads in `ps`
SECRET_HOMES = {"server.token": "the UAVEXP_TOKEN environment variable or the token file ($XDG_RUNTIME_DIR/uavexp/token)",
                "mavlink.signing_key": "mavlink.signing_key_file (a 0600 file) or a config file only you can read"}


def warn_command_line_secrets(overrides: list[str]) -> None:
    """Say so when a `--set` carries a secret (the value itself is never repeated)."""
    for text in overrides:
        key = text.split("=", 1)[0].strip()
        if key in SECRET_HOMES and text.split("=", 1)[1:] not in ([], [""], ['""']):
            log.warning("--set %s=...: a secret on the command line is readable by every user of this machine "
                        "(ps, /proc); give it in %s", key, SECRET_HOMES[key])


def load_config(path: str | Path | None = None, overrides: list[str] = ()) -> Config:
    """Read config.toml (or `path`), apply `--set` overrides, check every value."""
    if path and not Path(path).exists():  # a file the operator named must exist: no silent defaults
        raise ParamError("--config", str(path), "no such file")
    path = Path(path) if path else DEFAULT_CONFIG
    try:
        data = tomllib.loads(path.read_text()) if path.exists() else {}
    except OSError as exc:  # a directory, no permission
        raise ParamError("--config", str(path), f"cannot be read: {exc.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ParamError(str(path), "", f"is not valid TOML: {exc}") from None
    if not isinstance(data, dict):
        raise ParamError(str(path), "", "must hold tables of key = value")
    changes = _without_preset_defaults(_renamed(_flattened(data)))
    for text in overrides:  # after the file's: the command line wins over the file, old names or new
        section, key, value = parse_override(text)
        for new_section, values in _renamed({section: {key: value}}).items():
            changes.setdefault(new_section, {}).update(values)
    _checked_names(changes)
    changes = _with_realism(changes)
    config = Config()
    for name, values in changes.items():
        config = _replaced(config, name, from_mapping(SECTIONS[name], values, prefix=f"{name}."))
    return config


def render_toml(config: Config | None = None) -> str:
    """config.toml text with every key, its unit, range and meaning (`python -m app config`)."""
    config = config or Config()
    lines = ["# UAV-assisted multi-UGV exploration: every parameter, its unit and allowed range.",
             "# Defaults follow the thesis (../shared/reference/thesis.txt) unless noted.",
             "# Regenerate with `python -m app config > config.toml`; override with --set section.key=value."]
    for name, cls in SECTIONS.items():
        if name == "sim.world":
            lines += ["", "# ---- the embedded simulator alone: a real deployment sets nothing below ----"]
        lines += ["", *_summary(cls), f"[{name}]"]
        section = config.section(name)
        for f in dataclasses.fields(cls):
            m = f.metadata
            rng = ""
            if m.get("choices"):
                rng = " | ".join(str(c) for c in m["choices"])
            elif m.get("lo") is not None or m.get("hi") is not None:
                rng = f"[{m.get('lo', '')} .. {m.get('hi', '')}]".replace("None", "")
            unit = f" [{m['unit']}]" if m.get("unit") else ""
            comment = "; ".join(p for p in (m.get("doc", ""), rng) if p)
            value = getattr(section, f.name)
            if m.get("secret") and value:  # `app config` output lands in terminals, files and tickets
                value = MASK
            lines.append(f"{f.name} = {_toml_value(value)}  #{unit} {comment}".rstrip())
    return "\n".join(lines) + "\n"


def _summary(cls: type) -> list[str]:
    """A section's docstring up to its first blank line, as one comment line (none for the pipeline's
    parameter classes: their docstrings are dataclasses' generated signatures)."""
    if cls.__module__ != __name__:
        return []
    return ["# " + " ".join(cls.__doc__.strip().split("\n\n")[0].split())]


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)
