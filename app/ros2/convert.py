"""Between ROS 2 messages and the project's types (REP-103/105 frames, SI units).

Images follow sensor_msgs/Image's encodings (mono8, bgr8, rgb8; 16UC1 depth in millimetres and
32FC1 in metres, as realsense-ros publishes them); laser ranges follow REP-117: +inf (or past
range_max) is nothing within range, 0.0, NaN, -inf or short of range_min no measurement (NaN); poses are quaternions scalar-last as geometry_msgs has them.
"""

from __future__ import annotations

import cv2
import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, Quaternion, Twist, TwistStamped
from nav_msgs.msg import Odometry as OdometryMsg
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, LaserScan as LaserScanMsg
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from app.interfaces import LaserScan, Odometry
from pipeline.frames import pose2d, transform, yaw_of

DEPTH_MM = "16UC1"


# --- time ---------------------------------------------------------------------------------------

def stamp_s(stamp: Time) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def ros_time(t_s: float) -> Time:
    ns = max(0, int(round(t_s * 1e9)))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def header(t_s: float, frame_id: str) -> Header:
    return Header(stamp=ros_time(t_s), frame_id=frame_id)


# --- poses --------------------------------------------------------------------------------------

def pose_matrix(pose: Pose) -> np.ndarray:
    q = pose.orientation
    R = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix() if (q.x, q.y, q.z, q.w) != (0, 0, 0, 0) else np.eye(3)
    return transform(R, (pose.position.x, pose.position.y, pose.position.z))


def pose_msg(T: np.ndarray) -> Pose:
    x, y, z, w = Rotation.from_matrix(np.asarray(T)[:3, :3]).as_quat()
    p = np.asarray(T)[:3, 3]
    return Pose(position=Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)))


# --- UGV: scan, odometry, cmd_vel ------------------------------------------------------------------

def scan_from_msg(msg: LaserScanMsg, T_base_scan: np.ndarray) -> LaserScan:
    r = np.asarray(msg.ranges, np.float32).copy()
    # REP-117: past range_max is nothing within range (+inf); 0.0 (the LDS-01's no return), NaN,
    # -inf and returns closer than range_min measured nothing (NaN): they must not clear free space
    measured = np.isfinite(r) & (r >= msg.range_min)
    r[measured & (r > msg.range_max)] = np.inf
    r[~measured & ~np.isposinf(r)] = np.nan
    return LaserScan(stamp_s(msg.header.stamp), r, float(msg.angle_min), float(msg.angle_increment),
                     float(msg.range_min), float(msg.range_max), T_base_scan, msg.header.frame_id)


def scan_msg(scan: LaserScan, frame_id: str) -> LaserScanMsg:
    n = len(scan.ranges)
    return LaserScanMsg(header=header(scan.stamp_s, frame_id), angle_min=float(scan.angle_min),
                        angle_max=float(scan.angle_min + scan.angle_increment * (n - 1)),
                        angle_increment=float(scan.angle_increment), range_min=float(scan.range_min),
                        range_max=float(scan.range_max), ranges=np.asarray(scan.ranges, np.float32).tolist())


def odom_from_msg(msg: OdometryMsg) -> Odometry:
    return Odometry(stamp_s(msg.header.stamp), pose_matrix(msg.pose.pose), float(msg.twist.twist.linear.x),
                    float(msg.twist.twist.angular.z), msg.header.frame_id, msg.child_frame_id)


def odom_msg(odom: Odometry) -> OdometryMsg:
    m = OdometryMsg(header=header(odom.stamp_s, odom.frame_id), child_frame_id=odom.child_frame_id)
    m.pose.pose = pose_msg(odom.T_odom_base)
    m.twist.twist.linear.x, m.twist.twist.angular.z = float(odom.v), float(odom.w)
    return m


def twist(v: float, w: float, *, stamped: bool, t_s: float = 0.0, frame_id: str = "base_link"):
    tw = Twist()
    tw.linear.x, tw.angular.z = float(v), float(w)
    return TwistStamped(header=header(t_s, frame_id), twist=tw) if stamped else tw


def twist_values(msg) -> tuple[float, float]:
    tw = msg.twist if isinstance(msg, TwistStamped) else msg
    return float(tw.linear.x), float(tw.angular.z)


# --- cameras --------------------------------------------------------------------------------------

class ImageError(ValueError):
    """An image this console cannot read (encoding, size)."""


def image_array(msg: Image) -> np.ndarray:
    """(H, W) uint8 grey, (H, W, 3) uint8 BGR, or (H, W) float32 depth [m] (0: invalid)."""
    h, w, enc = msg.height, msg.width, msg.encoding
    channels, dtype = {"mono8": (1, np.uint8), "bgr8": (3, np.uint8), "rgb8": (3, np.uint8),
                       DEPTH_MM: (1, np.dtype("<u2") if not msg.is_bigendian else np.dtype(">u2")),
                       "32FC1": (1, np.dtype("<f4") if not msg.is_bigendian else np.dtype(">f4"))}.get(enc, (0, None))
    if dtype is None:
        raise ImageError(f"image encoding {enc!r}: expected mono8, bgr8, rgb8, 16UC1 or 32FC1")
    itemsize = np.dtype(dtype).itemsize
    if msg.step < w * channels * itemsize or len(msg.data) < msg.step * h:
        raise ImageError(f"image {w}x{h} {enc}: {len(msg.data)} bytes with step {msg.step} is too short")
    rows = np.frombuffer(bytes(msg.data), np.uint8, count=msg.step * h).reshape(h, msg.step)
    a = rows[:, :w * channels * itemsize].copy().view(dtype).reshape((h, w, channels) if channels > 1 else (h, w))
    if enc == "rgb8":
        return np.ascontiguousarray(a[..., ::-1])
    if enc == DEPTH_MM:
        return a.astype(np.float32) * np.float32(0.001)
    if enc == "32FC1":
        out = a.astype(np.float32)
        out[~np.isfinite(out)] = 0.0
        return out
    return a


def compressed_image_array(msg: CompressedImage) -> np.ndarray:
    """(H, W) uint8 grey or (H, W, 3) uint8 BGR from image_transport's compressed format
    ("bgr8; jpeg compressed bgr8", "mono8; jpeg compressed mono8", "rgb8; jpeg compressed bgr8": the
    original encoding, then the codec's; the codec's colour order is BGR, which is ours)."""
    original = msg.format.split(";")[0].strip()
    if original not in ("mono8", "bgr8", "rgb8"):
        raise ImageError(f"compressed format {msg.format!r}: expected a mono8, bgr8 or rgb8 image "
                         "(compressedDepth is not a colour frame)")
    a = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8),
                     cv2.IMREAD_GRAYSCALE if original == "mono8" else cv2.IMREAD_COLOR)
    if a is None:
        raise ImageError(f"compressed frame ({msg.format!r}, {len(msg.data)} bytes) does not decode")
    return a


def compressed_image_msg(a: np.ndarray, t_s: float, frame_id: str, *, quality: int) -> CompressedImage:
    """A uint8 grey or BGR frame as image_transport's compressed plugin publishes it (JPEG)."""
    enc = "bgr8" if a.ndim == 3 else "mono8"
    ok, data = cv2.imencode(".jpg", np.ascontiguousarray(a), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ImageError(f"a {a.shape} frame does not encode as JPEG")
    return CompressedImage(header=header(t_s, frame_id), format=f"{enc}; jpeg compressed {enc}", data=data.tobytes())


def image_msg(a: np.ndarray, t_s: float, frame_id: str) -> Image:
    """mono8 / bgr8 from uint8 arrays; depth [m] float32 as 16UC1 millimetres."""
    if a.dtype == np.uint8:
        enc, data = ("bgr8" if a.ndim == 3 else "mono8"), np.ascontiguousarray(a)
    else:
        enc, data = DEPTH_MM, np.clip(np.round(np.asarray(a, np.float64) * 1000.0), 0, 65535).astype("<u2")
    h, w = a.shape[:2]
    return Image(header=header(t_s, frame_id), height=h, width=w, encoding=enc, is_bigendian=0,
                 step=int(data.strides[0]), data=data.tobytes())


def camera_info_msg(K: np.ndarray, width: int, height: int, t_s: float, frame_id: str,
                    dist: np.ndarray | None = None) -> CameraInfo:
    K = np.asarray(K, float)
    P = np.zeros((3, 4))
    P[:, :3] = K
    return CameraInfo(header=header(t_s, frame_id), width=int(width), height=int(height), distortion_model="plumb_bob",
                      d=[float(v) for v in (np.zeros(5) if dist is None else dist)], k=K.ravel().tolist(),
                      r=np.eye(3).ravel().tolist(), p=P.ravel().tolist())


def camera_info_K(msg: CameraInfo) -> tuple[np.ndarray, np.ndarray]:
    d = np.zeros(5)
    d[:min(5, len(msg.d))] = list(msg.d)[:5]
    return np.asarray(msg.k, float).reshape(3, 3), d


# --- what the console publishes (its maps, cloud and poses: app/ros2/cdr.py) -----------------------

NAME_HEIGHT_M = 0.08  # [m] the UGV names' text height in RViz
NAME_Z_M = 0.35  # [m] the names float above the robots (0.192 m tall) and their arrows


def markers_msg(t_s: float, *, ids: dict[str, int], ugvs: dict[str, tuple[float, float, float]],
                frontiers: np.ndarray, paths: dict[str, np.ndarray]) -> MarkerArray:
    """UGV estimates (arrows, ns `ugv_estimates`) with their names (TEXT_VIEW_FACING, `ugv_names`),
    frontier cells (points, `frontiers`) and planned paths (line strips, `plans`) in `map`.

    Each UGV's markers have its id from `ids` (name -> id) in every message, so that RViz replaces
    them; the message starts with a DELETEALL, so that what is no longer drawn (a plan done, the
    frontiers gone) vanishes rather than stays at its last place."""
    out = MarkerArray(markers=[Marker(action=Marker.DELETEALL)])
    white = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
    for name, (x, y, yaw) in sorted(ugvs.items()):
        arrow = Marker(header=header(t_s, "map"), ns="ugv_estimates", id=ids[name], type=Marker.ARROW,
                       action=Marker.ADD, pose=pose_msg(pose2d(x, y, yaw, z=0.2)),
                       color=ColorRGBA(r=0.1, g=0.4, b=0.9, a=1.0))
        arrow.scale.x, arrow.scale.y, arrow.scale.z = 0.25, 0.04, 0.04
        label = Marker(header=header(t_s, "map"), ns="ugv_names", id=ids[name], type=Marker.TEXT_VIEW_FACING,
                       action=Marker.ADD, pose=pose_msg(pose2d(x, y, 0.0, z=NAME_Z_M)), color=white, text=name)
        label.scale.z = NAME_HEIGHT_M  # a text marker's only scale: the height of a capital letter
        out.markers += [arrow, label]
    if len(frontiers):
        m = Marker(header=header(t_s, "map"), ns="frontiers", id=0, type=Marker.POINTS, action=Marker.ADD,
                   color=ColorRGBA(r=0.15, g=0.45, b=0.9, a=1.0))
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = 0.04
        m.points = [Point(x=float(px), y=float(py), z=0.01) for px, py in np.asarray(frontiers).reshape(-1, 2)]
        out.markers.append(m)
    for name, xy in sorted(paths.items()):
        if len(xy) < 2:
            continue
        m = Marker(header=header(t_s, "map"), ns="plans", id=ids[name], type=Marker.LINE_STRIP, action=Marker.ADD,
                   color=ColorRGBA(r=0.8, g=0.15, b=0.6, a=1.0))
        m.pose.orientation.w = 1.0
        m.scale.x = 0.02
        m.points = [Point(x=float(px), y=float(py), z=0.02) for px, py in np.asarray(xy).reshape(-1, 2)]
        out.markers.append(m)
    return out


def planar_pose(T: np.ndarray) -> tuple[float, float, float]:
    return float(T[0, 3]), float(T[1, 3]), yaw_of(T)

