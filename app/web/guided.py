"""Guided UAV commands, as a ground station gives them: Hold, Return, Land (POST /api/uav/...).

Each goes to the vehicle over the mission's MAVLink link (app/mavlink/link.py `guided`) and is
answered with the vehicle's own answer, as QGroundControl reports a command's result: "accepted by
the vehicle" on its COMMAND_ACK, 409 naming PX4's result when it refuses (DENIED, FAILED, ... or no
COMMAND_ACK after the retries), "sent, no answer yet" when none came within ANSWER_S of mission
time (or ANSWER_WALL_S of wall time, on a slow simulated clock): the answer then comes as the
link's `guided_answer` event, with the `ticket` this route returns; 409 too when the UAV is not
flying or the link is down.

`router(...)` takes the server's dependencies and schemas (app/web/server.py `create_app` passes
them), so that this module does not import the server that registers it.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from pydantic import Field, create_model

from app.mission.mission import MissionConflict

ANSWER_S = 3.0  # mission seconds a guided command waits for the vehicle's COMMAND_ACK (PX4 answers in ms)
ANSWER_WALL_S = 5.0  # and wall seconds at most: at 0.1x, 3 mission seconds would hold the request 30 s
SUMMARY = {"hold": "Hold position (PX4 AUTO.LOITER); a survey in flight can resume from there",
           "return": "Return to launch (PX4 RTL: climb, fly home, land); ends a survey as interrupted",
           "land": "Land where the UAV is (PX4 AUTO.LAND); ends a survey as interrupted"}


def router(*, console_dep: Any, accepted: type, responses: dict) -> APIRouter:
    """POST /api/uav/hold | return | land on the console that `console_dep` resolves."""
    out = APIRouter(prefix="/api/uav", tags=["uav"])
    answered = create_model(
        "GuidedAccepted", __base__=accepted,
        ticket=(int, Field(description="the command's number: its guided_answer event carries it")),
        answer=(str | None, Field(description='"ACCEPTED", or null: no answer yet (it comes as an event)')))

    def route(action: str) -> None:
        def post(console):
            # MissionConflict -> 409 (the app's handler)
            ticket, answer = console.guided(action, answer_s=ANSWER_S, wall_s=ANSWER_WALL_S)
            if answer is None:
                message = f"UAV {action} sent; the vehicle's answer is said when it comes"
            elif answer == "ACCEPTED":
                message = f"UAV {action} accepted by the vehicle"
            else:
                raise MissionConflict(f"the vehicle refused {action}: {answer}")
            return answered(phase=console.status()["phase"], message=message, ticket=ticket, answer=answer)

        post.__annotations__ = {"console": console_dep}  # the dependency, as an object (not a string)
        post.__name__ = f"post_uav_{action}"
        out.add_api_route(f"/{action}", post, methods=["POST"], response_model=answered,
                          responses=responses, summary=SUMMARY[action])

    for action in SUMMARY:
        route(action)
    return out
