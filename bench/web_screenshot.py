"""Screenshot of a running ``mopp web`` page after two clicks, in headless Chromium (for the README).

    .venv/bin/mopp demo --web &    # the URL is its first line; wait for "the drive is done"
    .venv/bin/python -m bench.web_screenshot --url http://127.0.0.1:8321/ --start 27 --goal 63 \
        --hover 3 --out bench/results/web-demo-DATE.png

Needs Debian's ``chromium``; drives it with the test suite's DevTools client (bench/browser.py).
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
from pathlib import Path

from bench.browser import Browser, find_chromium
from mopp.testing import free_port

CENTRE = """(() => {{ const r = document.querySelector('#layer-nodes circle[data-id="{id}"]').getBoundingClientRect();
  return [r.left + r.width / 2, r.top + r.height / 2]; }})()"""
ROW = """(() => {{ const r = document.querySelectorAll('#routes tbody tr')[{index}].getBoundingClientRect();
  return [r.left + 5, r.top + r.height / 2]; }})()"""


async def shoot(args: argparse.Namespace, chromium: str) -> str:
    with tempfile.TemporaryDirectory() as profile:
        async with Browser(chromium, free_port(), Path(profile)) as browser:
            await browser.navigate(args.url)
            await browser.wait_for(f"document.querySelector('#layer-nodes circle[data-id=\"{args.goal}\"]') !== null")
            for node in (args.start, args.goal):
                x, y = await browser.evaluate(CENTRE.format(id=node))
                await browser.click(x, y)
            await browser.wait_for("document.querySelectorAll('#routes tbody tr').length > 0")
            if args.hover:
                x, y = await browser.evaluate(ROW.format(index=args.hover - 1))
                await browser.hover(x, y)
                await asyncio.sleep(0.3)
            await browser.screenshot(args.out)
            return await browser.evaluate("document.querySelector('#plan-info').textContent")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://127.0.0.1:8321/")
    parser.add_argument("--start", type=int, required=True)
    parser.add_argument("--goal", type=int, required=True)
    parser.add_argument("--hover", type=int, default=0, help="hover this route's table row (1-based)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    chromium = find_chromium()
    if chromium is None:
        print("web_screenshot: no chromium (apt-get install -y chromium)", file=sys.stderr)
        return 2
    print(asyncio.run(shoot(args, chromium)), "->", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
