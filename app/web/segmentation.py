"""GET /api/segmentation: the latest depth frame's segmentation layers as the 3D view draws them
(app/viz/layers.py): their sizes, a version that changes whenever they do, and whether they are a
preview (the frame segmented again after a parameter change) or the mission's own result."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request

from app.viz.layers import segmentation_of

router = APIRouter(prefix="/api", tags=["segmentation"])


@router.get("/segmentation", summary="Latest depth frame's segmentation layers: point counts, version, parameters")
def get_segmentation(request: Request) -> dict:
    frame = segmentation_of(request.app.state.console.mission)
    if frame is None:
        raise HTTPException(404, "no depth frame segmented yet: frames are processed from half the survey height up")
    return frame.as_dict()
