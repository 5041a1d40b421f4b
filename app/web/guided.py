"""Guided UAV commands, as a ground station gives them: Hold, Return, Land (POST /api/uav/...).

Each goes to the vehicle over the mission's MAVLink link (app/mavlink/link.py `guided`) and is
answered at once: Accepted when the command is on its way (its COMMAND_ACK, or a refusal, shows
in the event log and the telemetry), 409 when the UAV is not flying or the link is down.

`router(...)` takes the server's dependencies and schemas (app/web/server.py `create_app` passes
them), so that this module does not import the server that registers it.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

SUMMARY = {"hold": "Hold position (PX4 AUTO.LOITER); a survey in flight can resume from there",
           "return": "Return to launch (PX4 RTL: climb, fly home, land); ends a survey as interrupted",
           "land": "Land where the UAV is (PX4 AUTO.LAND); ends a survey as interrupted"}


def router(*, console_dep: Any, mutating: list, accepted: type, responses: dict) -> APIRouter:
    """POST /api/uav/hold | return | land on the console that `console_dep` resolves."""
    out = APIRouter(prefix="/api/uav", tags=["uav"])

    def route(action: str) -> None:
        def post(console):
            console.guided(action)  # MissionConflict -> 409 (the app's handler)
            return accepted(phase=console.mission.phase, message=f"UAV {action} sent")

        post.__annotations__ = {"console": console_dep}  # the dependency, as an object (not a string)
        post.__name__ = f"post_uav_{action}"
        out.add_api_route(f"/{action}", post, methods=["POST"], response_model=accepted, dependencies=mutating,
                          responses=responses, summary=SUMMARY[action])

    for action in SUMMARY:
        route(action)
    return out
