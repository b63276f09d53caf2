"""What the web page's camera thumbnail costs (mopp/web/vehicle.py): per received frame, and per picture made.

    .venv/bin/python -m bench.bench_web_camera [--runs 60] [--out bench/results/web-camera-DATE.md]

Per received frame the page's server keeps the raw payload (the bus has already copied it out of Zenoh);
only when a page asks, at most twice a second, is the newest frame decoded, downscaled and JPEG-encoded.
Measured at two camera sizes (KITTI's 1241x376 and 1280x720), medians of ``--runs`` timings.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

from mopp.web.vehicle import THUMBNAIL_INTERVAL_S, encode_thumbnail
from shared.messages import StereoFrame, decode

SIZES = ((376, 1241), (720, 1280))


def median_ms(work, runs: int) -> float:
    times = []
    for _ in range(runs):
        started = time.perf_counter()
        work()
        times.append((time.perf_counter() - started) * 1000)
    return statistics.median(times)


def measure(height: int, width: int, runs: int) -> dict:
    rng = np.random.default_rng(0)
    picture = (np.add.outer(np.arange(height), np.arange(width)) // 3 % 256).astype(np.uint8)
    picture = np.clip(picture.astype(np.int16) + rng.integers(-20, 20, picture.shape), 0, 255).astype(np.uint8)
    payload = StereoFrame.from_arrays("00", 1, 0.1, picture, picture).encode()
    frame = decode(StereoFrame, payload)
    jpeg = encode_thumbnail(frame)
    return {"size": f"{width}x{height}", "payload_kb": len(payload) / 1024,
            "copy_ms": median_ms(lambda: bytes(bytearray(payload)), runs),  # what the bus's to_bytes costs
            "decode_ms": median_ms(lambda: decode(StereoFrame, payload), runs),
            "encode_ms": median_ms(lambda: encode_thumbnail(frame), runs), "jpeg_kb": len(jpeg) / 1024}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=60)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    rows = [measure(h, w, args.runs) for h, w in SIZES]
    lines = ["| camera | payload | copy per frame | decode + downscale + JPEG per picture | picture |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['size']} stereo | {r['payload_kb']:.0f} kB | {r['copy_ms']:.3f} ms | "
                     f"{r['decode_ms']:.2f} + {r['encode_ms']:.2f} ms | {r['jpeg_kb']:.1f} kB |")
    worst = max(r["decode_ms"] + r["encode_ms"] for r in rows)
    lines.append(f"\nAt most one picture per {THUMBNAIL_INTERVAL_S} s whatever the number of pages: "
                 f"<= {worst / (THUMBNAIL_INTERVAL_S * 1000):.2%} of one core for the pictures, plus the copy "
                 "per received frame (at 10 Hz).")
    print("\n".join(lines))
    if args.out:
        args.out.write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
