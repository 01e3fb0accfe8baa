"""What ended an episode, as integer codes readable from the TensorDict."""

from __future__ import annotations

from enum import IntEnum

__all__ = ["Event", "COLLISION_EVENTS"]


class Event(IntEnum):
    """Event codes of ``"event"`` (root: what ended the episode) and ``(group, "event")`` (what
    happened to each vehicle at this step). A collision code on a vehicle names the culprit."""

    NONE = 0
    GOAL = 1
    OBSTACLE = 2
    ROUTE = 3
    """Collision along the route: both states clear, the chord between them crosses an obstacle."""
    VEHICLE = 4
    OUT_OF_MAP = 5
    TIME_LIMIT = 6


COLLISION_EVENTS = (Event.OBSTACLE, Event.ROUTE, Event.VEHICLE, Event.OUT_OF_MAP)
"""The vehicle's own events that terminate it, in the priority used when several happen at once."""
