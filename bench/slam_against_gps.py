"""ATE of SLAM trajectories of the kitti-raw-0926 street drive against its OXTS GPS positions.

GPS latitude/longitude/altitude become local east/north/up metres (equirectangular about the first packet),
interpolated at the frames' times (``times.txt``; the packets' own times are sample number / 100 Hz, the same
origin, so the alignment is approximate to ~10 ms). Reported per trajectory: SE(3)- and Sim(3)-aligned ATE
and path lengths. GPS position accuracy there is ~0.3 m, so differences below that are noise.

Usage: ``python -m bench.slam_against_gps --data <shared>/data/kitti-raw-0926 TRAJECTORY.txt ...``
(trajectories as ``mopp slam-offline --kitti <shared>/data/kitti-raw-0926 --sequence r0926 --out DIR`` writes
them, ``DIR/trajectory.txt``).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from services.slam.evaluation import absolute_trajectory_error, path_length
from shared.kitti import read_poses_file
from shared.oxts import read_oxts_folder

EARTH_RADIUS_M = 6378137.0


def gps_poses(data: Path, times: np.ndarray) -> np.ndarray:
    """(N, 4, 4) identity-rotation poses at the GPS positions (east, north, up) interpolated at ``times``."""
    packets = read_oxts_folder(data / "oxts")
    t = np.array([p.time for p in packets])
    lat = np.array([p.latitude for p in packets])
    lon = np.array([p.longitude for p in packets])
    alt = np.array([p.altitude for p in packets])
    east = np.radians(lon - lon[0]) * EARTH_RADIUS_M * math.cos(math.radians(lat[0]))
    north = np.radians(lat - lat[0]) * EARTH_RADIUS_M
    poses = np.tile(np.eye(4), (len(times), 1, 1))
    for axis, values in enumerate((east, north, alt - alt[0])):
        poses[:, axis, 3] = np.interp(times, t, values)
    return poses


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="the kitti-raw-0926 folder (oxts/, sequences/r0926/)")
    parser.add_argument("trajectories", nargs="+")
    args = parser.parse_args(argv)
    data = Path(args.data)
    times = np.loadtxt(data / "sequences" / "r0926" / "times.txt")
    for path in args.trajectories:
        estimate = read_poses_file(path)
        n = min(len(estimate), len(times))
        gps = gps_poses(data, times[:n])
        se3 = absolute_trajectory_error(estimate[:n], gps)
        sim3 = absolute_trajectory_error(estimate[:n], gps, with_scale=True)
        print(f"{path}: {n} frames, ATE against GPS: SE(3) {se3.rmse:.3f} m, Sim(3) {sim3.rmse:.3f} m "
              f"(scale {sim3.scale:.3f}); path {path_length(estimate[:n]):.1f} m, GPS {path_length(gps):.1f} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
