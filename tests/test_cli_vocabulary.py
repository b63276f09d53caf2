"""``mopp COMMAND --help`` stays light (no numpy, torch, OpenCV or Zenoh imported), and the one flag vocabulary
(mopp/options/vocabulary.py) with its old spellings as hidden aliases that still work."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

from mopp.cli import COMMANDS, PARSERS
from mopp.options import demo, export, pareto, plan, synth
from mopp.options.vocabulary import split_plan

REPO_ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "torch", "cv2", "zenoh", "scipy", "gtsam", "aiohttp", "matplotlib", "numba")

# Every command's --help in one fresh interpreter, in turn: what any of them imported is still in sys.modules
# afterwards, so the check is stricter than one process per command and costs one start-up.
HELP_ALL = """
import contextlib, io, json, sys
from mopp.cli import COMMANDS, main
found = {}
for name in COMMANDS:
    with contextlib.redirect_stdout(io.StringIO()) as out:
        try:
            code = main([name, "--help"])
        except SystemExit as exc:  # the light commands' own argparse exits after the help
            code = exc.code
    found[name] = {"code": code, "usage": out.getvalue().startswith("usage: mopp " + name),
                   "heavy": [m for m in HEAVY if m in sys.modules]}
print(json.dumps(found))
""".replace("HEAVY", repr(HEAVY))


def test_every_help_imports_nothing_heavy():
    done = subprocess.run([sys.executable, "-c", HELP_ALL], cwd=REPO_ROOT, capture_output=True, text=True,
                          timeout=60, check=True)
    found = json.loads(done.stdout)
    assert set(found) == set(COMMANDS)
    for name, seen in found.items():
        assert seen["code"] == 0 and seen["usage"], (name, seen)
        assert seen["heavy"] == [], f"mopp {name} --help imported {seen['heavy']}"


def test_light_parsers_are_the_commands_own():
    """Every command whose module is heavy is listed with a light parser; the light lists agree with the
    heavy modules they stand in for."""
    from mopp.synth.route import ROUTES
    from services.planner.search.pareto import BACKENDS

    assert set(PARSERS) <= set(COMMANDS)
    assert set(COMMANDS) - set(PARSERS) == {"status", "detect", "plot"}  # light modules already
    assert pareto.BACKENDS == BACKENDS and tuple(sorted(ROUTES)) == synth.ROUTE_NAMES


def parsed(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    return parser.parse_args(argv)


def test_plan_ends_new_and_old_spellings():
    parser = plan.build_parser()
    from mopp.options.vocabulary import plan_ends

    assert plan_ends(parser, parsed(parser, ["--plan", "3:17"])) == ("3", "17")
    assert plan_ends(parser, parsed(parser, ["--start", "3", "--goal", "17"])) == ("3", "17")
    assert plan_ends(parser, parsed(parser, ["--xy", "--plan", "1.5,2:-3,4"])) == ("1.5,2", "-3,4")
    for bad in (["--plan", "3:17", "--start", "3"], ["--start", "3"], [], ["--plan", "3"], ["--plan", "1:2:3"]):
        with pytest.raises(SystemExit) as exc:
            plan_ends(parser, parsed(parser, bad))
        assert exc.value.code == 2


def test_other_aliases_set_the_same_option():
    assert parsed(plan.build_parser(), ["--plan", "1:2", "--all"]).all_routes is True
    assert parsed(plan.build_parser(), ["--plan", "1:2", "--all-routes"]).all_routes is True
    assert parsed(synth.build_parser(), ["--out", "x", "--quiet"]).no_progress is True
    assert parsed(synth.build_parser(), ["--out", "x", "--no-progress"]).no_progress is True
    assert parsed(export.build_parser(), ["geojson", "--out", "o", "--plan", "p.json"]).plan_file == "p.json"
    assert parsed(export.build_parser(), ["geojson", "--out", "o", "--plan-file", "p.json"]).plan_file == "p.json"
    args = parsed(demo.build_parser(), ["--start", "3", "--goal", "9"])
    assert (args.start, args.goal) == (3, 9)
    with pytest.raises(ValueError, match="START:GOAL"):
        split_plan("3-17")


def test_old_spellings_are_hidden_from_help():
    for parser, hidden in ((plan.build_parser(), ("--start", "--goal", "--all ")),
                           (synth.build_parser(), ("--quiet",)),
                           (export.build_parser(), ("--plan ",)),
                           (pareto.build_parser(), ("--start", "--goal"))):
        text = parser.format_help()
        assert not [flag for flag in hidden if flag in text], text


def test_pareto_runs_with_both_spellings(tmp_path, capsys):
    from mopp.pareto_cli import main

    edges = tmp_path / "edges.csv"
    edges.write_text("a,b,distance,car\n1,2,1,5\n2,3,1,5\n1,3,4,0\n")
    answers = []
    for argv in (["--plan", "1:3"], ["--start", "1", "--goal", "3"]):
        assert main(["--edges", str(edges), *argv, "--json", "--backend", "python"]) == 0
        answers.append(json.loads(capsys.readouterr().out)["paths"])
    assert answers[0] == answers[1] == [{"nodes": [1, 2, 3], "cost": [2, 10]}, {"nodes": [1, 3], "cost": [4, 0]}]
    assert main(["--edges", str(edges), "--plan", "1:x"]) == 2
    assert "node ids must be integers" in capsys.readouterr().err
