"""Verification by the owner, as the fleet asks for it and takes its answer.

The fleet never sees images or the candidate's 3-D points: it sends the query's :class:`PlaceDescriptor`
to ``<owner>/slam/verify`` (the owner runs its loop detector's own geometric check, services/slam/verify.py)
and gets a :class:`~shared.messages.VerifyReply`. Here the reply becomes an :class:`InterLoop` or a refusal:
``decode`` has checked the numbers are finite and in range; this checks what only the fleet knows (the reply
is about the keyframes it asked about, the rotation is a rotation, enough inliers).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.messages import PlaceDescriptor, VerifyReply, VerifyRequest, pose_from_list

MIN_INLIERS = 50  # the owner's own loop threshold (services/slam/loop_closing.py LoopConfig.min_inliers)
ROTATION_TOLERANCE = 1e-3  # |R^T R - I| and |det R - 1|: a reply's rotation must be one


class RelativePoseRefused(ValueError):
    """A verified relative pose the fleet does not take (one line: why)."""


@dataclass(frozen=True)
class InterLoop:
    """A verified match between two vehicles' keyframes, in fleet ids (shared/keyframe_id.py labels).

    ``T_a_b``: keyframe ``b``'s camera pose in keyframe ``a``'s camera frame. ``a`` is the candidate (its
    owner verified), ``b`` the query.
    """

    a: int
    b: int
    T_a_b: np.ndarray
    inliers: int


def verify_request(candidate: int, query: PlaceDescriptor) -> VerifyRequest:
    """The query payload asking the owner of keyframe ``candidate`` (its own id) about ``query``."""
    return VerifyRequest(candidate, query.encode())


def check_rotation(T: np.ndarray) -> str | None:
    """None when the 3x3 block of ``T`` is a proper rotation (within ROTATION_TOLERANCE), else why not."""
    R = np.asarray(T, float)[:3, :3]
    if not np.isfinite(T).all():
        return "relative pose has non-finite numbers"
    if np.abs(R.T @ R - np.eye(3)).max() > ROTATION_TOLERANCE or abs(np.linalg.det(R) - 1) > ROTATION_TOLERANCE:
        return "relative pose rotation is not a rotation"
    return None


def inter_loop(reply: VerifyReply, candidate: int, query: int, a: int, b: int,
               min_inliers: int = MIN_INLIERS) -> InterLoop | None:
    """The :class:`InterLoop` ``a -> b`` (fleet ids) of the owner's ``reply``; None when the owner refused;
    :class:`RelativePoseRefused` when the reply is not about (candidate, query) or its pose is unusable."""
    if (reply.candidate, reply.keyframe) != (candidate, query):
        raise RelativePoseRefused(f"reply is about keyframes {reply.candidate}/{reply.keyframe}, "
                                  f"asked about {candidate}/{query}")
    if not reply.verified:
        return None
    T = pose_from_list(reply.relative_pose)
    problem = check_rotation(T)
    if problem is not None:
        raise RelativePoseRefused(problem)
    if reply.inliers < min_inliers:
        return None
    return InterLoop(a, b, T, reply.inliers)


__all__ = ["MIN_INLIERS", "InterLoop", "RelativePoseRefused", "check_rotation", "inter_loop", "verify_request"]
