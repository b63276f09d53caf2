"""MCAP of the demo: run ``mopp demo --record`` and read the file back with the ``mcap`` reader.

Prints one row per channel (schema, encoding, messages, bytes, mean message size) and the run's size;
writes the table to bench/results/record-demo-DATE.md. ``--mcap FILE`` only reads an existing file.

    .venv/bin/python bench/bench_record.py                 # demo (~1 min) + table
    .venv/bin/python bench/bench_record.py --mcap run.mcap # table of an existing recording
"""

from __future__ import annotations

import argparse
import datetime as dt
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def table(path: Path) -> list[str]:
    from mcap.reader import make_reader

    sizes: Counter = Counter()
    counts: Counter = Counter()
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        for _schema, channel, message in reader.iter_messages():
            counts[channel.topic] += 1
            sizes[channel.topic] += len(message.data)
    rows = ["| topic | schema | encoding | messages | bytes | mean bytes |", "|---|---|---|---:|---:|---:|"]
    for channel in sorted(summary.channels.values(), key=lambda c: c.id):
        schema = summary.schemas.get(channel.schema_id)
        n = counts[channel.topic]
        rows.append(f"| `{channel.topic}` | {schema.name if schema else '-'} | {channel.message_encoding} | {n} | "
                    f"{sizes[channel.topic]} | {sizes[channel.topic] // max(n, 1)} |")
    stats = summary.statistics
    rows.append(f"\n{stats.message_count} messages on {stats.channel_count} channels; file {path.stat().st_size} "
                f"bytes; summary counts agree with the messages read: "
                f"{dict(counts) == {summary.channels[c].topic: k for c, k in stats.channel_message_counts.items()}}")
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mcap", type=Path, help="read this file instead of running the demo")
    args = parser.parse_args()
    lines = [f"# MCAP of `mopp demo --record` ({dt.date.today()})", ""]
    if args.mcap is None:
        out = Path(tempfile.mkdtemp(prefix="mopp-record-"))
        path = out / "run.mcap"
        started = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "mopp.cli", "demo", "--out", str(out), "--record", str(path)],
                              cwd=ROOT)
        if done.returncode != 0:
            print("bench_record: the demo failed", file=sys.stderr)
            return 1
        elapsed = time.perf_counter() - started
        lines.append(f"`mopp demo --record run.mcap` on the default synthetic town: {elapsed:.0f} s")
    else:
        path = args.mcap
        lines.append(f"`{path.name}`")
    lines += ["", *table(path)]
    text = "\n".join(lines) + "\n"
    print(text)
    results = ROOT / "bench" / "results" / f"record-demo-{dt.date.today()}.md"
    results.write_text(text)
    print(f"written {results}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
