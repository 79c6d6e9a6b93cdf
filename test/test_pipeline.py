"""`pipeline` runs each node in its own process: a node that ends on its own stops the others; signals are passed
on."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from byenc_ros.nodes.pipeline import run_nodes

NODE = """
import signal, sys, time
from pathlib import Path
Path(sys.argv[1]).write_text("started")
signal.signal(signal.SIGINT, lambda *_: (Path(sys.argv[1]).write_text("interrupted"), sys.exit(0)))
time.sleep(60)
"""


@pytest.fixture
def fake_nodes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    (tmp_path / "waiting_node.py").write_text(NODE)
    (tmp_path / "failing_node.py").write_text("import sys, time\ntime.sleep(1.0)\nsys.exit(3)\n")
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    return tmp_path


def test_a_node_that_ends_on_its_own_stops_the_others_and_gives_its_status(fake_nodes: Path):
    marker = fake_nodes / "waiting.txt"
    started = time.monotonic()
    assert run_nodes(["waiting_node", "failing_node"], [str(marker)]) == 3
    assert marker.read_text() == "interrupted"  # Ctrl-C'd, not killed, and long before its 60 s sleep ended
    assert time.monotonic() - started < 30


def test_a_signal_to_the_pipeline_is_passed_on_to_every_node(fake_nodes: Path):
    markers = [fake_nodes / "first.txt", fake_nodes / "second.txt"]
    code = ("import sys\nfrom byenc_ros.nodes.pipeline import run_nodes\n"
            "sys.exit(run_nodes(['waiting_node'], [sys.argv[1]]))\n")
    launchers = [subprocess.Popen([sys.executable, "-c", code, str(m)], cwd=Path(__file__).parents[1])
                 for m in markers]
    deadline = time.monotonic() + 30
    while not all(m.exists() for m in markers) and time.monotonic() < deadline:
        time.sleep(0.05)
    launchers[0].send_signal(signal.SIGINT)
    launchers[1].send_signal(signal.SIGTERM)
    # SIGINT: the node's handler ran and it exited 0; SIGTERM passed on as SIGTERM, whose default action ended
    # that node: 128 + 15, as a shell says it
    assert [launcher.wait(timeout=30) for launcher in launchers] == [0, 128 + signal.SIGTERM]
    assert [m.read_text() for m in markers] == ["interrupted", "started"]
