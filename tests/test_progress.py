"""Progress lines: written at once, and the status between them when work goes quiet."""

import time

from cerlla.progress import Heartbeat


def test_the_heartbeat_writes_the_status_when_no_line_came_for_a_while():
    lines: list[str] = []
    calls = iter(range(1000))
    with Heartbeat(lines.append, lambda: f"status {next(calls)}", every=0.05) as beat:
        beat.line("started")
        time.sleep(0.18)                                   # quiet: about three status lines
        beat.line("new example")
        quiet_until = len(lines)
    time.sleep(0.1)                                        # stopped: no more
    assert lines[0] == "started" and "new example" in lines
    assert 2 <= lines.index("new example") - 1 <= 4
    assert all(line.startswith("status") for line in lines[1:lines.index("new example")])
    assert len(lines) == quiet_until


def test_a_busy_run_gets_no_status_lines():
    lines: list[str] = []
    with Heartbeat(lines.append, lambda: "status", every=0.2) as beat:
        for i in range(10):
            beat.line(f"line {i}")
            time.sleep(0.01)
    assert lines == [f"line {i}" for i in range(10)]
