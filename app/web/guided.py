"""Guided UAV commands, as a ground station gives them: Hold, Return, Land (POST /api/uav/...).

Each goes to the vehicle over the mission's MAVLink link (app/mavlink/link.py `guided`) and is
answered at once: Accepted when the command is on its way (its COMMAND_ACK, or a refusal, shows
in the event log and the telemetry), 409 when the UAV is not flying or the link is down.
"""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter

from app.web.server import CONFLICT, UNAUTHORIZED, Accepted, ConsoleDep, Mutating

router = APIRouter(prefix="/api/uav", tags=["uav"])

Action = Literal["hold", "return", "land"]
SUMMARY = {"hold": "Hold position (PX4 AUTO.LOITER); a survey in flight can resume from there",
           "return": "Return to launch (PX4 RTL: climb, fly home, land); ends a survey as interrupted",
           "land": "Land where the UAV is (PX4 AUTO.LAND); ends a survey as interrupted"}


def _guided(console, action: Action) -> Accepted:
    console.guided(action)
    return Accepted(phase=console.mission.phase, message=f"UAV {action} sent")


@router.post("/hold", response_model=Accepted, dependencies=Mutating, responses={**CONFLICT, **UNAUTHORIZED},
             summary=SUMMARY["hold"])
def post_hold(console: ConsoleDep) -> Accepted:
    return _guided(console, "hold")


@router.post("/return", response_model=Accepted, dependencies=Mutating, responses={**CONFLICT, **UNAUTHORIZED},
             summary=SUMMARY["return"])
def post_return(console: ConsoleDep) -> Accepted:
    return _guided(console, "return")


@router.post("/land", response_model=Accepted, dependencies=Mutating, responses={**CONFLICT, **UNAUTHORIZED},
             summary=SUMMARY["land"])
def post_land(console: ConsoleDep) -> Accepted:
    return _guided(console, "land")
