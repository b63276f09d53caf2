"""Click to plan in Foxglove: what the 3D panel publishes when a user clicks, and the keyframe it means.

The 3D panel's publish tool sends a point or a pose on a client channel (the WebSocket protocol's
``clientPublish``), JSON-encoded since the bridge offers only ``json``:

| topic (the panel's default) | schema | sets |
|---|---|---|
| ``/clicked_point`` | ``geometry_msgs/msg/PointStamped`` (``{"point": {"x", "y", "z"}}``) | start, then goal, in turn |
| ``/initialpose`` | ``geometry_msgs/msg/PoseWithCovarianceStamped`` (``{"pose": {"pose": {"position"}}}``) | start |
| ``/move_base_simple/goal`` | ``geometry_msgs/msg/PoseStamped`` (``{"pose": {"position"}}``) | goal |

Positions are in the ``map`` frame (z up, mopp/frames.py); each is snapped to the nearest keyframe in the
ground plane, and once a start and a goal are set the bridge asks the planner (mopp/foxglove_bridge.py).

>>> clicked("/clicked_point", b'{"header": {"frame_id": "map"}, "point": {"x": 1, "y": 2, "z": 0}}')
('next', (1.0, 2.0))
>>> clicked("/move_base_simple/goal", b'{"pose": {"position": {"x": 3, "y": 4, "z": 0}}}')
('goal', (3.0, 4.0))
>>> nearest_keyframe({"nodes": [{"id": 7, "position": [0, 0, 10]}, {"id": 8, "position": [0, 0, 20]}]}, (12, 0))
(7, 2.0)
"""

from __future__ import annotations

import json
import math

from mopp.frames import to_map

CLICK_TOPICS = {"/clicked_point": "next", "/initialpose": "start", "/move_base_simple/goal": "goal"}


class ClickError(ValueError):
    """A published message that is no click the bridge understands; the message says why, in one line."""


def _number(value: object, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ClickError(f"{what} must be a finite number, got {str(value)[:40]!r}")
    return float(value)


def clicked(topic: str, payload: bytes) -> tuple[str, tuple[float, float]]:
    """(role: ``start``, ``goal`` or ``next``; map-frame x, y) of a message on a click topic; ClickError."""
    role = CLICK_TOPICS.get(topic)
    if role is None:
        raise ClickError(f"{topic[:60]!r} is not a click topic; publish on {', '.join(CLICK_TOPICS)}")
    try:
        body = json.loads(payload)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ClickError(f"a message on {topic} that is not JSON") from None
    point = body.get("point") if isinstance(body, dict) else None
    if topic == "/initialpose" and isinstance(body, dict):
        body = body.get("pose")
    if point is None and isinstance(body, dict):
        pose = body.get("pose")
        point = pose.get("position") if isinstance(pose, dict) else None
    if not isinstance(point, dict):
        raise ClickError(f"a message on {topic} without a position")
    return role, (_number(point.get("x"), "x"), _number(point.get("y"), "y"))


def nearest_keyframe(graph: dict | None, xy: tuple[float, float]) -> tuple[int, float]:
    """(id, ground distance in metres) of the keyframe nearest the map-frame point ``xy``; ClickError on no map."""
    nodes = [n for n in (graph or {}).get("nodes", []) if len(n.get("position") or []) == 3]
    if not nodes:
        raise ClickError("the map has no keyframes yet")
    positions = to_map([n["position"] for n in nodes])
    distances = [math.hypot(p[0] - xy[0], p[1] - xy[1]) for p in positions]
    best = min(range(len(nodes)), key=distances.__getitem__)
    return int(nodes[best]["id"]), round(distances[best], 3)


__all__ = ["CLICK_TOPICS", "ClickError", "clicked", "nearest_keyframe"]
