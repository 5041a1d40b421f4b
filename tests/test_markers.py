"""ArUco detection and marker poses on rendered images, against the poses they were rendered at."""

import dataclasses
import logging

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.localization import LocalizationParams
from pipeline.markers import (MarkerDetector, camera_matrix, marker_object_points, marker_texture,
                              render_markers, solve_marker_pose)

W, H = 1280, 720
K = camera_matrix(W, H, 69.0)
P = LocalizationParams()


def T_camera_marker(x, y, z, yaw_deg, tilt_deg=(0.0, 0.0)):
    """A marker facing a downward camera: its +z towards the camera, yaw about the optical axis."""
    R = (Rotation.from_euler("xyz", [np.pi + np.radians(tilt_deg[0]), np.radians(tilt_deg[1]), 0.0])
         * Rotation.from_euler("z", np.radians(yaw_deg)))
    T = np.eye(4)
    T[:3, :3] = R.as_matrix()
    T[:3, 3] = (x, y, z)
    return T


def view(markers, *, seed=0, blur=0.8, noise=2.0, params=P, background=110, quiet_cells=1.0):
    img = render_markers(K, (W, H), markers, dictionary_name=params.dictionary,
                         marker_size_m=params.marker_size_m, background=background, quiet_cells=quiet_cells)
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(img, (0, 0), blur).astype(np.float32) + rng.normal(0, noise, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def project(T, size=P.marker_size_m):
    uv = (marker_object_points(size) @ T[:3, :3].T + T[:3, 3]) @ K.T
    return uv[:, :2] / uv[:, 2:]


def heading(T):
    """In-image heading of the marker's +x [deg]."""
    return np.degrees(np.arctan2(T[1, 0], T[0, 0]))


CASES = [  # x, y, z [m] in the camera frame, yaw, tilt [deg]
    (0.0, 0.0, 1.06, 30.0, (0, 0)),
    (0.35, -0.2, 1.06, 179.0, (2, -1)),
    (-0.4, 0.25, 1.06, -179.0, (-1, 2)),
    (0.1, 0.1, 1.5, -90.0, (3, 0)),
    (-0.6, -0.3, 2.3, 135.0, (0, 3)),
]


@pytest.mark.parametrize("x,y,z,yaw,tilt", CASES)
def test_pose_of_a_rendered_marker_matches_the_truth(x, y, z, yaw, tilt):
    T = T_camera_marker(x, y, z, yaw, tilt)
    # Far away a near-frontal marker is often ambiguous in tilt (test_planar_ambiguity); accept it here.
    det = MarkerDetector(dataclasses.replace(P, min_ambiguity_ratio=1.0), K, expected_ids=[7])
    fd = det.detect(view([(7, T)], seed=int(100 * z)))
    assert [d.marker_id for d in fd.detections] == [7], fd
    d = fd.detections[0]
    assert np.abs(d.corners - project(T)).max() < 0.25  # px
    lateral = np.linalg.norm(d.T_camera_marker[:2, 3] - T[:2, 3])
    assert lateral < 0.002 * z  # [m]
    assert abs(d.T_camera_marker[2, 3] - z) < 0.012 * z
    dyaw = (heading(d.T_camera_marker) - heading(T) + 180) % 360 - 180
    assert abs(dyaw) < 0.5  # [deg]
    assert d.reprojection_error_px < 0.5
    assert d.distance_m == pytest.approx(np.linalg.norm(T[:3, 3]), rel=0.015)
    los = -T[:3, 3] / np.linalg.norm(T[:3, 3])
    assert np.degrees(d.view_angle_rad) == pytest.approx(np.degrees(np.arccos(T[:3, 2] @ los)), abs=3.0)


@pytest.mark.parametrize("yaw", [0.5, 33.0])
def test_corners_on_a_thin_white_margin_over_a_dark_robot(yaw):
    """The simulator's board: 5 mm of white, then the dark TurtleBot3 plate. The edge fit keeps
    to the black-to-white step; cornerSubPix is pulled outwards by the second corner."""
    T = T_camera_marker(0.15, -0.1, 1.06, yaw)
    img = view([(3, T)], background=40, quiet_cells=0.35)
    edges = MarkerDetector(P, K).detect(img).detections[0]
    assert np.abs(edges.corners - project(T)).max() < 0.2
    assert np.linalg.norm(edges.T_camera_marker[:3, 3] - T[:3, 3]) < 0.003
    subpix = MarkerDetector(dataclasses.replace(P, corner_refinement="subpix", min_ambiguity_ratio=1.0), K)
    assert np.abs(subpix.detect(img).detections[0].corners - project(T)).max() > 1.0


def test_full_resolution_search_gives_the_same_pose():
    T = T_camera_marker(0.2, 0.1, 1.06, 60.0)
    img = view([(3, T)])
    a = MarkerDetector(P, K).detect(img).detections[0]
    b = MarkerDetector(dataclasses.replace(P, detect_scale=1.0), K).detect(img).detections[0]
    assert np.abs(a.corners - b.corners).max() < 0.1
    assert np.linalg.norm(a.T_camera_marker[:3, 3] - T[:3, 3]) < 0.01


def test_marker_frame_follows_the_texture():
    """+x to the texture's right (increasing column), +y to its top row: a camera above sees it so."""
    T = T_camera_marker(0.0, 0.0, 1.0, 0.0)  # marker x = camera x (image right), y = image up
    d = MarkerDetector(P, K).detect(view([(5, T)])).detections[0]
    c = d.corners  # TL, TR, BR, BL of the texture
    assert c[1, 0] > c[0, 0] and c[3, 1] > c[0, 1]  # TR right of TL; BL below TL in the image
    assert abs(heading(d.T_camera_marker)) < 0.5
    tex = marker_texture(P.dictionary, 5, cell_px=4, quiet_cells=1)
    assert tex.shape == (36, 36) and tex[0, 0] == 255 and tex[4, 4] == 0  # white quiet zone, black border


def test_unknown_ids_are_ignored_with_a_warning(caplog):
    img = view([(3, T_camera_marker(-0.3, 0.0, 1.06, 0.0)), (42, T_camera_marker(0.3, 0.0, 1.06, 0.0))])
    det = MarkerDetector(P, K, expected_ids=[3, 4])
    with caplog.at_level(logging.WARNING, logger="pipeline.markers"):
        fd = det.detect(img)
        det.detect(img)
    assert [d.marker_id for d in fd.detections] == [3]
    assert fd.unknown_ids == (42,)
    warnings = [r for r in caplog.records if "42" in r.getMessage()]
    assert len(warnings) == 1  # once per id, not once per frame


def test_duplicate_ids_are_reported_and_not_used():
    img = view([(3, T_camera_marker(-0.3, 0.0, 1.06, 0.0)), (3, T_camera_marker(0.3, 0.1, 1.06, 90.0)),
                (4, T_camera_marker(0.0, -0.25, 1.06, 10.0))])
    fd = MarkerDetector(P, K, expected_ids=[3, 4]).detect(img)
    assert fd.duplicate_ids == (3,)
    assert [d.marker_id for d in fd.detections] == [4]


def test_markers_at_the_border_are_rejected():
    p = dataclasses.replace(P, border_margin_px=20.0)
    T = T_camera_marker(0.0, 0.0, 1.06, 0.0)
    corners = project(T)
    # Slide the marker so that its leftmost corner is 10 px from the left edge.
    T[0, 3] -= (corners[:, 0].min() - 10.0) * T[2, 3] / K[0, 0]
    fd = MarkerDetector(p, K).detect(view([(3, T)]))
    assert not fd.detections
    assert [(r.marker_id, r.reason) for r in fd.rejected] == [(3, "border")]
    T[0, 3] += 30.0 * T[2, 3] / K[0, 0]  # 40 px in: fine
    assert [d.marker_id for d in MarkerDetector(p, K).detect(view([(3, T)])).detections] == [3]


def test_oblique_views_are_rejected():
    p = dataclasses.replace(P, max_view_angle_deg=40.0)
    steep = T_camera_marker(0.0, 0.0, 0.9, 20.0, tilt_deg=(50.0, 0.0))
    fd = MarkerDetector(p, K).detect(view([(3, steep)]))
    assert [(r.marker_id, r.reason) for r in fd.rejected] == [(3, "oblique")]
    mild = T_camera_marker(0.0, 0.0, 0.9, 20.0, tilt_deg=(30.0, 0.0))
    d = MarkerDetector(p, K).detect(view([(3, mild)])).detections[0]
    assert np.degrees(d.view_angle_rad) == pytest.approx(30.0, abs=2.0)


def test_planar_ambiguity():
    """A small, far, tilted marker: both IPPE solutions fit, with mirrored tilts."""
    T = T_camera_marker(0.02, 0.0, 4.0, 10.0, tilt_deg=(20.0, 0.0))
    rng = np.random.default_rng(3)
    corners = project(T) + rng.normal(0, 0.05, (4, 2))
    r = solve_marker_pose(3, corners, K=K, dist=None, params=P, image_size=(W, H))
    assert r.reason == "ambiguous"
    # Told that near-equal fits are fine, it returns the better one and keeps the other.
    loose = dataclasses.replace(P, min_ambiguity_ratio=1.0)
    d = solve_marker_pose(3, corners, K=K, dist=None, params=loose, image_size=(W, H))
    assert d.alt_reprojection_error_px >= d.reprojection_error_px
    tilts = sorted(np.degrees(np.arccos(-X[2, 2])) for X in (d.T_camera_marker, d.T_camera_marker_alt))
    assert tilts[1] == pytest.approx(20.0, abs=6.0)  # one of them is the truth
    # Close up, the same tilt is unambiguous.
    near = T_camera_marker(0.02, 0.0, 0.8, 10.0, tilt_deg=(20.0, 0.0))
    d = solve_marker_pose(3, project(near) + rng.normal(0, 0.05, (4, 2)), K=K, dist=None, params=P,
                          image_size=(W, H))
    assert d.ambiguity_ratio > P.min_ambiguity_ratio
    assert np.degrees(np.arccos(-d.T_camera_marker[2, 2])) == pytest.approx(20.0, abs=2.0)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="K has shape"):
        MarkerDetector(P, np.eye(4))
    with pytest.raises(ValueError, match="uint8"):
        MarkerDetector(P, K).detect(np.zeros((H, W), np.float32))
    with pytest.raises(ValueError, match="DICT_NOPE"):
        MarkerDetector(dataclasses.replace(P, dictionary="DICT_NOPE"), K)
