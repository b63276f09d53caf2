"""The command line's first impressions: --version, the no-router line, cheap --help, quiet logs."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from importlib.metadata import version

import pytest

from mopp.testing import free_port
from shared.progress import on_terminal, progress_bar


def mopp(*argv: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mopp.cli", *argv], capture_output=True, text=True,
                          timeout=timeout)


def test_version_prints_the_installed_version():
    result = mopp("--version")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"mopp {version('mopp')}"


@pytest.mark.parametrize("command", ["status", "plan"])
def test_no_router_is_one_line_with_a_hint_and_no_rust_path(command):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    extra = ["--start", "0", "--goal", "1"] if command == "plan" else []
    result = mopp(command, "--connect", endpoint, *extra)
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "cannot reach the router" in lines[0] and endpoint in lines[0]
    assert "start one with `mopp up`" in lines[0]
    assert ".rs" not in lines[0] and "Traceback" not in result.stderr


@pytest.mark.parametrize("command", ["detect", "detector"])
def test_help_of_the_detector_commands_does_not_import_torch(command):
    probe = ("import sys\nfrom mopp.cli import main\n"
             f"try:\n    main([{command!r}, '--help'])\nexcept SystemExit:\n    pass\n"
             "print('TORCH' if 'torch' in sys.modules else 'NO-TORCH', file=sys.stderr)")
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert "--threshold" in result.stdout  # the real help, with the model options
    assert result.stderr.strip().splitlines()[-1] == "NO-TORCH"


def test_detector_options_still_validate_after_the_lazy_imports():
    from mopp.detect import build_parser

    args = build_parser().parse_args(["x.png", "--size", "320x1024", "--classes", "car,bus", "--rows", "0.2:1"])
    assert (args.size, args.classes, args.rows) == ((320, 1024), ("car", "bus"), (0.2, 1.0))
    with pytest.raises(SystemExit):
        build_parser().parse_args(["x.png", "--size", "100x100"])


def test_progress_bar_is_silent_off_a_terminal():
    log = io.StringIO()
    assert list(progress_bar(range(50), file=log, desc="frames")) == list(range(50))
    assert log.getvalue() == ""
    assert not on_terminal(log)


def test_progress_bar_draws_on_a_terminal():
    leader, follower = os.openpty()
    with os.fdopen(follower, "w") as terminal:
        assert on_terminal(terminal)
        for _ in progress_bar(range(5), file=terminal, desc="frames", mininterval=0):
            pass
    drawn = _read_pending(leader)
    os.close(leader)
    assert "frames" in drawn and "5/5" in drawn


def _read_pending(leader: int) -> str:
    """All that the terminal holds: one read may return only the first draw (seen under load)."""
    import select

    chunks = []
    while select.select([leader], [], [], 0.5)[0]:
        try:
            chunk = os.read(leader, 4096)
        except OSError:  # the follower side is closed and drained
            break
        if not chunk:
            break
        chunks.append(chunk)
    return b"".join(chunks).decode(errors="replace")


def test_a_requested_bar_stays_off_when_not_enabled():
    leader, follower = os.openpty()
    with os.fdopen(follower, "w") as terminal:
        for _ in progress_bar(range(5), file=terminal, enabled=False):
            pass
        terminal.write("end")
        terminal.flush()
    assert os.read(leader, 4096) == b"end"
    os.close(leader)


def test_plot_help_does_not_load_matplotlib_and_drawing_still_works(tmp_path):
    probe = ("import sys\nfrom mopp.cli import main\ntry:\n    main(['plot', '--help'])\nexcept SystemExit:\n    pass\n"
             "print('MPL' if 'matplotlib' in sys.modules else 'NO-MPL', file=sys.stderr)")
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert result.stderr.strip().splitlines()[-1] == "NO-MPL"
    from mopp.plot import draw_plan

    graph = {"nodes": [{"id": i, "position": [0.0, 0.0, 10.0 * i]} for i in range(3)],
             "edges": [{"a": 0, "b": 1, "kind": "odometry"}, {"a": 1, "b": 2, "kind": "odometry"}]}
    plan = {"start": 0, "goal": 2, "objectives": ["distance", "car"], "layer": "keyframes",
            "paths": [{"nodes": [0, 1, 2], "cost": [20.0, 1.0]}]}
    out = draw_plan(graph, plan, tmp_path / "plan.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
