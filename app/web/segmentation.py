"""GET /api/segmentation: the latest depth frame's segmentation layers as the 3D view draws them
(app/viz/layers.py): their sizes, a version that changes whenever they do, and whether they are a
preview (the frame segmented again after a parameter change) or the mission's own result.

`view_version` is the version the 3D view's scene last sent to the browsers (null with no 3D view).
The view is framed from another origin, so the console page cannot see it drawn: what it can know,
and says on the Tuning tab, is that the server sent it ("preview sent at mission t")."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request

from app.viz.layers import segmentation_of

router = APIRouter(prefix="/api", tags=["segmentation"])


def _view_version(app) -> int | None:
    """The segmentation version the live 3D view has sent (app/viz/scene.py), None without one."""
    scene = getattr(getattr(app.state, "live", None), "scene", None)
    version = getattr(scene, "_seg_version", None)
    return version if isinstance(version, int) and version >= 0 else None


@router.get("/segmentation", summary="Latest depth frame's segmentation layers: point counts, version, parameters, "
                                     "and the version the 3D view was sent")
def get_segmentation(request: Request) -> dict:
    console = request.app.state.console
    frame = segmentation_of(console.mission, console.view())
    if frame is None:
        raise HTTPException(404, "no depth frame segmented yet: frames are processed from half the survey height up")
    return {**frame.as_dict(), "view_version": _view_version(request.app)}
