"""Synthetic streets for the fleet's unit tests: 3-D points with ORB-like descriptors, seen by vehicles.

Plain data, no bus: a street is rows of facade points on both sides of a straight road (camera convention:
x right, y down, z forward), each with a random 32-byte descriptor; a vehicle's keyframe sees the points
5-40 m ahead, as pixels with noise and descriptors with a few bits flipped (another viewpoint, another
exposure). Each vehicle's map is in its own frame (its first keyframe is the identity), as a SLAM's is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.fleet.descriptors import place_from_message
from services.fleet.merged_graph import VehicleTrack
from shared.messages import PlaceDescriptor
from shared.place_words import place_words

K = np.array([[700.0, 0, 620.0], [0, 700.0, 187.0], [0, 0, 1]])
WIDTH, HEIGHT = 1240, 375


@dataclass
class Street:
    points: np.ndarray  # (N, 3) world
    descriptors: np.ndarray  # (N, 32) uint8


def street(rng: np.random.Generator, length: float = 320.0, per_metre: int = 10, shift_x: float = 0.0) -> Street:
    n = int(length * per_metre)
    side = rng.choice([-1.0, 1.0], n)
    points = np.column_stack([side * rng.uniform(7, 12, n) + shift_x, rng.uniform(-6, 1.2, n),
                              rng.uniform(0, length, n)])
    return Street(points, rng.integers(0, 256, (n, 32), dtype=np.uint8))


def camera_at(z: float, x: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[0, 3], pose[2, 3] = x, z
    return pose


def flip_bits(rows: np.ndarray, rng: np.random.Generator, bits: int = 10) -> np.ndarray:
    flips = np.zeros((len(rows), 256), np.uint8)
    flips[np.arange(len(rows))[:, None], rng.random((len(rows), 256)).argsort(axis=1)[:, :bits]] = 1
    return rows ^ np.packbits(flips, axis=1)


@dataclass
class View:
    """What one keyframe holds: pixels, descriptors and stereo points in its own camera frame."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    points_cam: np.ndarray


def view(s: Street, pose: np.ndarray, rng: np.random.Generator) -> View:
    cam = (s.points - pose[:3, 3]) @ pose[:3, :3]
    uv = cam[:, :2] / np.maximum(cam[:, 2:3], 1e-6) * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2])
    seen = (cam[:, 2] > 5) & (cam[:, 2] < 40) & (uv[:, 0] >= 0) & (uv[:, 0] < WIDTH) & (uv[:, 1] >= 0) & (
        uv[:, 1] < HEIGHT)
    idx = np.flatnonzero(seen)
    return View((uv[idx] + rng.normal(0, 0.4, (len(idx), 2))).astype(np.float32),
                flip_bits(s.descriptors[idx], rng), cam[idx] + rng.normal(0, 0.02, (len(idx), 3)) * cam[idx, 2:3] / 10)


def descriptor(vehicle: str, keyframe: int, v: View) -> PlaceDescriptor:
    return PlaceDescriptor(vehicle, keyframe, keyframe * 10, place_words(v.descriptors), len(v.keypoints),
                           v.keypoints.astype(np.float32).tobytes(), v.descriptors.tobytes())


def place(vehicle: str, keyframe: int, v: View):
    return place_from_message(descriptor(vehicle, keyframe, v), vehicle)


def track(label: str, truth: list[np.ndarray], drift_deg_per_kf: float = 0.0) -> VehicleTrack:
    """A vehicle's published map of ``truth`` poses: in its own frame, with a slow heading drift."""
    origin = np.linalg.inv(truth[0])
    out = VehicleTrack(label)
    pose = np.eye(4)
    for i, world in enumerate(truth):
        if i:
            step = np.linalg.inv(truth[i - 1]) @ world
            angle = np.radians(drift_deg_per_kf)
            turn = np.eye(4)
            turn[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
            pose = pose @ turn @ step
        out.poses[i] = pose if i else origin @ world
        out.prev[i] = i - 1 if i else None
    return out
