"""Guided UAV commands, as a ground station gives them: Hold, Return, Land (POST /api/uav/...).

Each goes to the vehicle over the mission's MAVLink link (app/mavlink/link.py `guided`) and is
answered with the vehicle's own answer, as QGroundControl reports a command's result: Accepted
"accepted by the vehicle" on its COMMAND_ACK, 409 naming PX4's result when it refuses (DENIED,
FAILED, ... or no COMMAND_ACK after the retries), Accepted "sent, no answer yet" when none came
within ANSWER_S of wall time (it shows in the log when it comes); 409 too when the UAV is not
flying or the link is down.

`router(...)` takes the server's dependencies and schemas (app/web/server.py `create_app` passes
them), so that this module does not import the server that registers it.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from app.mission.mission import MissionConflict

ANSWER_S = 3.0  # wall seconds a guided command waits for the vehicle's COMMAND_ACK (PX4 answers in ms)
SUMMARY = {"hold": "Hold position (PX4 AUTO.LOITER); a survey in flight can resume from there",
           "return": "Return to launch (PX4 RTL: climb, fly home, land); ends a survey as interrupted",
           "land": "Land where the UAV is (PX4 AUTO.LAND); ends a survey as interrupted"}


def router(*, console_dep: Any, accepted: type, responses: dict) -> APIRouter:
    """POST /api/uav/hold | return | land on the console that `console_dep` resolves."""
    out = APIRouter(prefix="/api/uav", tags=["uav"])

    def route(action: str) -> None:
        def post(console):
            answer = console.guided(action, answer_s=ANSWER_S)  # MissionConflict -> 409 (the app's handler)
            if answer is None:
                message = f"UAV {action} sent, no answer from the vehicle within {ANSWER_S:g} s"
            elif answer == "ACCEPTED":
                message = f"UAV {action} accepted by the vehicle"
            else:
                raise MissionConflict(f"the vehicle refused {action}: {answer}")
            return accepted(phase=console.mission.phase, message=message)

        post.__annotations__ = {"console": console_dep}  # the dependency, as an object (not a string)
        post.__name__ = f"post_uav_{action}"
        out.add_api_route(f"/{action}", post, methods=["POST"], response_model=accepted,
                          responses=responses, summary=SUMMARY[action])

    for action in SUMMARY:
        route(action)
    return out
