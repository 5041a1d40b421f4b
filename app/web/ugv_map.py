"""The map the UGVs used (DESIGN section 7), as map_server files: what `GET /api/map.pgm` leaves out.

The merged occupancy map holds only what the UGVs' LiDARs saw; their costmaps also carry the UAV
obstacle layer (the boxes and the floor holes the UAV found, holes being invisible to a LiDAR).
- GET /api/costmap.pgm + .yaml: that UAV obstacle layer, as nav2 publishes a costmap layer
  (lethal cells occupied, cells with no information unknown);
- GET /api/combined_map.pgm + .yaml: the merged map with the UAV layer's lethal cells occupied, a
  map that map_server serves to a robot that never saw the holes.

Both come from the costmap the fleet built for the exploration (every UGV's UAV layer is the same),
so they exist once the exploration has started (404 before).
"""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import Response

from app.export import maps as export
from app.mission.views import MissionSnapshot
from pipeline.frames import GridMap

router = APIRouter(prefix="/api", tags=["results"])

PGM = {"image/x-portable-graymap": {}}
YAML = {"application/x-yaml": {}}
NOT_YET = {404: {"description": "the exploration has not started: the UGVs have used no map yet"}}


def _file(content: bytes, media_type: str, filename: str) -> Response:
    return Response(content, media_type=media_type, headers={"Content-Disposition": f'attachment; filename="{filename}"'})


def uav_layer(request: Request) -> tuple[GridMap, np.ndarray]:
    """(GridMap, (H, W) uint8 costs) of the UAV obstacle layer the UGVs' costmaps hold."""
    return _uav_layer(request.app.state.console.view())


def _uav_layer(snapshot: MissionSnapshot) -> tuple[GridMap, np.ndarray]:
    if snapshot.uav_layer is None:
        raise HTTPException(404, "no UGV map yet: the costmaps are built when the exploration starts")
    grid, layer = snapshot.uav_layer
    return grid, layer.copy()


def _combined(request: Request) -> tuple[GridMap, np.ndarray]:
    snapshot = request.app.state.console.view()
    grid, layer = _uav_layer(snapshot)
    merged = snapshot.merged_map
    if merged is None:
        raise HTTPException(404, "no merged map yet: it exists once the UGVs' first scans are merged")
    merged_grid, data = merged
    if merged_grid != grid:  # the fleet builds both on one grid; anything else is a bug to see, not to hide
        raise HTTPException(409, f"merged map {merged_grid} and costmap {grid} differ in geometry")
    return grid, export.combined_map(data, layer)


@router.get("/costmap.pgm", response_class=Response, responses={**NOT_YET, 200: {"content": PGM}},
            summary="The UAV obstacle layer of the UGVs' costmaps as a map_server PGM (lethal: occupied)")
def get_costmap_pgm(request: Request) -> Response:
    _, layer = uav_layer(request)
    return _file(export.map_pgm(export.costmap_occupancy(layer)), "image/x-portable-graymap", "costmap.pgm")


@router.get("/costmap.yaml", response_class=Response, responses={**NOT_YET, 200: {"content": YAML}},
            summary="map_server YAML for costmap.pgm")
def get_costmap_yaml(request: Request) -> Response:
    grid, _ = uav_layer(request)
    return _file(export.map_yaml(grid, image="costmap.pgm").encode(), "application/x-yaml", "costmap.yaml")


@router.get("/combined_map.pgm", response_class=Response, responses={**NOT_YET, 200: {"content": PGM}},
            summary="The merged map with the UAV's obstacles and holes occupied, as a map_server PGM")
def get_combined_pgm(request: Request) -> Response:
    _, data = _combined(request)
    return _file(export.map_pgm(data), "image/x-portable-graymap", "combined_map.pgm")


@router.get("/combined_map.yaml", response_class=Response, responses={**NOT_YET, 200: {"content": YAML}},
            summary="map_server YAML for combined_map.pgm")
def get_combined_yaml(request: Request) -> Response:
    grid, _ = _combined(request)
    return _file(export.map_yaml(grid, image="combined_map.pgm").encode(), "application/x-yaml", "combined_map.yaml")
