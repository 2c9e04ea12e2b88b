"""build_once: a cache folder that processes starting together build once, whole, and never
remove while another reads it."""

from __future__ import annotations

import multiprocessing as mp
import time
from pathlib import Path

import pytest

from cerlla.io import build_once


def _slow_build(log: Path):
    """A build that takes a while and writes its marker last, logging each time it runs."""
    def build(tmp: Path) -> None:
        with log.open("a") as f:
            f.write("built\n")
        (tmp / "weights.bin").write_bytes(b"w" * 100_000)
        time.sleep(0.3)
        (tmp / "config.json").write_text("{}")
    return build


def _ask(target: str, log: str, barrier, results) -> None:
    barrier.wait()
    try:
        out = build_once(Path(target), _slow_build(Path(log)), marker="config.json")
        results.put(("ok", len((out / "weights.bin").read_bytes()), (out / "config.json").read_text()))
    except Exception as err:  # noqa: BLE001 - the test reports whatever a process met
        results.put(("error", repr(err), ""))


def test_processes_that_ask_at_once_build_once_and_each_read_the_whole_folder(tmp_path):
    ctx = mp.get_context("fork")
    target, log = tmp_path / "cache" / "model-abc", tmp_path / "builds.log"
    barrier, results = ctx.Barrier(4), ctx.Queue()
    procs = [ctx.Process(target=_ask, args=(str(target), str(log), barrier, results)) for _ in range(4)]
    for p in procs:
        p.start()
    got = [results.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(timeout=60)
    assert got == [("ok", 100_000, "{}")] * 4
    assert log.read_text() == "built\n"
    assert sorted(p.name for p in target.parent.iterdir()) == ["model-abc", "model-abc.lock"]


def test_a_folder_without_its_marker_is_built_again_and_a_whole_one_is_left_alone(tmp_path):
    target, log = tmp_path / "model", tmp_path / "builds.log"
    target.mkdir()
    (target / "weights.bin").write_bytes(b"half")  # an older build, cut off before its marker
    for stale in ("model.build-x1y2", "model.tmp", "model.tmp4242"):   # folders of builds killed mid-way
        (tmp_path / stale).mkdir()
        (tmp_path / stale / "weights.bin").write_bytes(b"half")
    (tmp_path / "model.v2.build-abc").mkdir()      # another cache's build under way: not this one's
    build_once(target, _slow_build(log), marker="config.json")
    assert len((target / "weights.bin").read_bytes()) == 100_000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["builds.log", "model", "model.lock", "model.v2.build-abc"]
    build_once(target, _slow_build(log), marker="config.json")
    assert log.read_text() == "built\n"


def test_a_failed_build_leaves_nothing_half_and_the_next_ask_builds(tmp_path):
    target, log = tmp_path / "model", tmp_path / "builds.log"

    def broken(tmp: Path) -> None:
        (tmp / "weights.bin").write_bytes(b"w")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        build_once(target, broken, marker="config.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.lock"]
    with pytest.raises(RuntimeError, match="left no config.json"):
        build_once(target, lambda tmp: None, marker="config.json")
    assert not target.exists()
    build_once(target, _slow_build(log), marker="config.json")
    assert (target / "config.json").read_text() == "{}"
