"""``<vehicle>/slam/verify``: the owner of a keyframe checks another vehicle's candidate match.

The fleet (services/fleet) proposes "your keyframe c may show the place of that vehicle's keyframe q" and
sends q's place descriptor (its ORB keypoints and descriptors, no image). The owner holds c's stereo points,
so it runs its own loop detector's geometric check (services/slam/loop_closing.py ``verify_loop_geometry``:
ratio matching, PnP-RANSAC, refinement, the same ``min_inliers``) and answers q's pose in c's camera frame,
or a refusal saying why. The check is the one that accepts the vehicle's own loops, so a match between two
vehicles passes the same bar as a revisit by one.
"""

from __future__ import annotations

import numpy as np

from services.slam.loop_closing import LoopConfig, verify_loop_geometry
from services.slam.places import HeldPlace
from shared.messages import MessageError, VerifyReply, VerifyRequest, decode, pose_to_list


def answer(payload: bytes, held: dict[int, HeldPlace], K: np.ndarray | None,
           config: LoopConfig | None = None) -> VerifyReply:
    """The reply to one verify query's ``payload``; MessageError (one line) when the payload is not a valid
    request. A request about a keyframe this vehicle does not hold is refused in the reply, not an error."""
    request = decode(VerifyRequest, payload)
    query = request.place()  # MessageError when the descriptor inside is malformed or non-finite
    candidate = held.get(request.candidate)
    if candidate is None or K is None:
        why = "no calibration yet" if K is None else f"keyframe {request.candidate} is not held here"
        return VerifyReply(request.candidate, query.keyframe, False, why, 0, 0)
    keypoints, descriptors = query.features()
    check = verify_loop_geometry(keypoints.astype(np.float64), descriptors, candidate.points_cam.astype(np.float64),
                                 candidate.descriptors, K, config or LoopConfig())
    if not check.verified or check.T_a_b is None or not np.isfinite(check.T_a_b).all():
        return VerifyReply(request.candidate, query.keyframe, False, check.reason[:300], check.matches,
                           min(check.inliers, check.matches))
    return VerifyReply(request.candidate, query.keyframe, True, "verified", check.matches, check.inliers,
                       pose_to_list(check.T_a_b))


__all__ = ["MessageError", "answer"]
