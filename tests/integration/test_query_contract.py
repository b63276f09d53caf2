"""What an outside client sees of MOPP's queryables, over a real router and a real planner process.

- every reply carries the queryable's own key, so ``zenoh get 'mopp/stats/*'`` tells who answered;
- ``mopp plan`` escapes every value and the planner decodes it: whatever the user types reaches the
  planner as one value, never as extra parameters (checked with hypothesis through the real CLI).
"""

from __future__ import annotations

import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mopp.cli import main as mopp_main
from services.planner.requests import INTEGER, _shown
from shared import keys
from tests.integration.test_planner_service import feed_map

pytestmark = pytest.mark.integration

# Command-line arguments are str without NUL; lone surrogates are what Python makes of non-UTF-8 argv.
ARGUMENT = st.text(st.characters(exclude_categories=("Cs",), exclude_characters="\x00"), max_size=30)
KNOWN = range(41)  # feed_map's square drive: keyframes 0..40


def test_replies_carry_the_key_of_the_service_that_answered(make_stack):
    stack = make_stack(["router", "planner"])
    consolidated = stack.get(keys.STATS_PATTERN)
    assert [r.key for r in consolidated] == [keys.stats("planner")]
    assert [r.key for r in stack.get(keys.STATS_PATTERN, all_replies=True)] == [keys.stats("planner")]
    assert [r.key for r in stack.get(f"{keys.PREFIX}/$*raph")] == [keys.GRAPH]


def run_plan(capsys, endpoint: str, *args: str) -> tuple[int, str, str]:
    capsys.readouterr()
    code = mopp_main(["plan", "--connect", endpoint, "--json", "--timeout", "10", *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_mopp_plan_delivers_every_value_intact(make_stack, endpoint, capsys):
    stack = make_stack(["router", "planner"])
    feed_map(stack)

    # The two cases the outside test found: an objective smuggling a goal, and a value with a blank.
    code, _, err = run_plan(capsys, endpoint, "--start=0", "--goal=3", "--objectives=car;goal=1")
    assert code == 1 and "unknown objective(s) car;goal=1" in err
    code, out, _ = run_plan(capsys, endpoint, "--start= 3", "--goal=5")
    assert code == 0 and json.loads(out)["start"] == 3

    @settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
    @given(start=ARGUMENT)
    def start_reaches_the_planner_as_typed(start: str) -> None:
        code, out, err = run_plan(capsys, endpoint, f"--start={start}", "--goal=3")
        value = start.strip()
        if INTEGER.fullmatch(value) and int(value) in KNOWN:
            assert code == 0, err
            assert json.loads(out)["start"] == int(value)
        else:
            assert code == 1 and "the planner refused the request" in err
            assert "start" in err
            if not INTEGER.fullmatch(value):
                assert _shown(value) in err

    @settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
    @given(objectives=ARGUMENT)
    def objectives_never_change_another_parameter(objectives: str) -> None:
        code, out, err = run_plan(capsys, endpoint, "--start=0", "--goal=3", f"--objectives={objectives}")
        if code == 0:
            plan = json.loads(out)
            assert (plan["start"], plan["goal"]) == (0, 3)
            assert plan["objectives"] == [n.strip() for n in objectives.split(",") if n.strip()]
        else:
            assert code == 1 and "objective" in err, err

    start_reaches_the_planner_as_typed()
    objectives_never_change_another_parameter()
