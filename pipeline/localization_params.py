"""Parameters of marker detection (pipeline/markers.py) and of the UGV pose estimators
(pipeline/localization.py): one frozen dataclass, the `[localization]` section of config.toml."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.params import param


@dataclass(frozen=True)
class LocalizationParams:
    estimator: str = param("default", choices=("default", "thesis"),
                           doc="thesis: Algorithm 1 as published; default: our estimator")
    min_readings: int = param(10, lo=1, hi=10000, doc="readings before a pose is published")
    min_seconds: float = param(5.0, unit="s", lo=0.0, hi=600.0, doc="time since the first reading")
    marker_size_m: float = param(0.10, unit="m", lo=0.01, hi=1.0, doc="ArUco marker side")
    dictionary: str = param("DICT_5X5_1000", choices=(
        "DICT_4X4_50", "DICT_4X4_100", "DICT_4X4_250", "DICT_4X4_1000", "DICT_5X5_50",
        "DICT_5X5_100", "DICT_5X5_250", "DICT_5X5_1000", "DICT_6X6_250", "DICT_6X6_1000",
        "DICT_ARUCO_ORIGINAL"), doc="cv2.aruco predefined dictionary")
    marker_offset_m: float = param(0.10, unit="m", lo=-1.0, hi=1.0,
                                   doc="UGV centre = marker centre + this along the marker's +x (eq. 3.2)")
    # Detection (pipeline/markers.py)
    corner_refinement: str = param("edges", choices=("edges", "subpix", "apriltag", "contour", "none"),
                                   doc="edges: lines fitted to each side at full resolution (bench/localization.py)")
    detect_scale: float = param(0.5, lo=0.1, hi=1.0,
                                doc="image scale for the marker search (corners refined at full size)")
    border_margin_px: float = param(3.0, unit="px", lo=0.0, hi=100.0,
                                    doc="detections with a corner this close to the image border are rejected")
    max_view_angle_deg: float = param(45.0, unit="deg", lo=1.0, hi=89.0,
                                      doc="rejected beyond this angle between marker normal and line of sight")
    min_ambiguity_ratio: float = param(1.5, lo=1.0, hi=100.0,
                                       doc="IPPE: ambiguous when alt/best reprojection error is below this ...")
    ambiguity_normal_deg: float = param(15.0, unit="deg", lo=0.0, hi=180.0,
                                        doc="... and the two solutions' normals differ by more than this")
    max_reprojection_error_px: float = param(2.0, unit="px", lo=0.01, hi=50.0,
                                             doc="detections fitting worse than this are rejected")
    # Default estimator
    max_tilt_deg: float = param(20.0, unit="deg", lo=1.0, hi=90.0,
                                doc="default: readings with the marker normal farther than this from map +z dropped")
    weight_centre_sigma: float = param(0.6, lo=0.05, hi=10.0,
                                       doc="default: weight exp(-(r/sigma)^2), r = off-centre distance / half diagonal")
    weight_reprojection_px: float = param(0.3, unit="px", lo=0.01, hi=10.0,
                                          doc="default: weight 1 / (1 + (error/this)^2)")
    outlier_k: float = param(3.0, lo=1.0, hi=20.0, doc="default: outliers beyond k robust sigmas (MAD)")
    outlier_floor_m: float = param(0.01, unit="m", lo=0.0, hi=1.0,
                                   doc="default: robust position sigma never below this")
    outlier_floor_deg: float = param(1.0, unit="deg", lo=0.0, hi=90.0,
                                     doc="default: robust yaw sigma never below this")
    # Self-calibration (pipeline/mount_calibration.py)
    self_calibrate: bool = param(True, doc="at the survey's end, take the camera's tilt (mount error times the "
                                           "attitude estimate's bias) from the depth frames' floor and place "
                                           "every marker reading and obstacle again through the calibrated mount")
    self_calibration_min_frames: int = param(30, lo=3, hi=100000,
                                             doc="self-calibration: depth frames with a fitted floor it needs")
