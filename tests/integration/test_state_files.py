"""A service whose state file is damaged comes up anyway: the file is moved aside, loudly, and the
map is rebuilt from the peers (real router, real planner process)."""

from __future__ import annotations

import pytest

from services.planner.map.state import PlannerState
from shared import keys
from shared.messages import KeyframeEvent
from shared.store import MessageStore

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("kind", ["truncated", "garbage header"])
def test_planner_with_a_damaged_state_file_starts_and_says_which_file(make_stack, tmp_path, kind):
    state = tmp_path / "state"
    state.mkdir()

    path = state / "planner.sqlite"
    written = PlannerState(store=MessageStore(path))
    for i in range(400):
        pose = [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, float(i)]
        written.on_keyframe(KeyframeEvent(i, i, float(i), pose, i - 1 if i else None, i - 1 if i else None,
                                          1.0 if i else 0.0))
    written.store.close()
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if kind == "truncated" else b"\x00garbage" * 13 + data[104:])

    stack = make_stack(["router", "planner"], env={"MOPP_STATE_DIR": str(state)})  # raises if not up
    [moved] = state.glob("planner.sqlite.corrupt-*Z")
    [line] = [x for x in stack.logs("planner").splitlines() if "is damaged" in x]
    assert "ERROR" in line and str(path) in line and moved.name in line
    assert "Traceback" not in stack.logs("planner")
    assert stack.child("planner").running()
    graph = stack.get(keys.GRAPH)[0].json()
    assert graph["nodes"] == []  # nothing to rebuild from: no SLAM on this bus
