"""Crash safety: a run killed at any moment (``kill -9``), interrupted (Ctrl-C) and resumed, any
number of times, ends with every frame in its results exactly once, and every ``.rrd`` whole."""

from __future__ import annotations

import json
import os
import random
import signal
import struct
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from semslam import runner
from semslam.config import build_config
from semslam.recording import reader, recording_files

from .conftest import REPO

FRAMES = 60
RUN = ["plane", "--plugin", "tests.plugins.probe", "--plugin", "tests.plugins.slow", "--detector", "probe", "--odometry", "probe_odometry", "--writers", "map_ply", "--frames", str(FRAMES)]
#: a commit every 5 frames (the recording's batch), each frame 20 ms longer: a kill lands anywhere
# the mask guard off: its track history and memory start again at a resume (README), and these
# tests compare a resumed run's every figure with an uninterrupted one's
ENV = dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="400", SEMSLAM_RECORDING__BATCH_FRAMES="5", SEMSLAM_TEST_FRAME_S="0.02", SEMSLAM_GUARD__ENABLED="false")
RGB = "world/camera/image/rgb"


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "semslam.apps.cli", *args]


def _journal_lines(out: Path) -> int:
    try:
        return (out / "per_frame.jsonl").read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def _run_until(args: list[str], out: Path, lines: int, sig: int | None) -> subprocess.CompletedProcess:
    """Start ``semslam run``; once its journal holds ``lines`` lines send ``sig`` (None: let it end)."""
    proc = subprocess.Popen(_cli(*args), cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 60
    while sig is not None and proc.poll() is None and _journal_lines(out) < lines:
        assert time.monotonic() < deadline, "the run did not get that far"
        time.sleep(0.005)
    if sig is not None and proc.poll() is None:
        proc.send_signal(sig)
    text = proc.communicate(timeout=60)[0].decode(errors="replace")
    return subprocess.CompletedProcess(args, proc.returncode, text)


def _tum(p: Path) -> list[str]:
    return [line for line in p.read_text().splitlines() if line and not line.startswith("#")]


def _verify(path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, f"{path.name}: {r.stdout}{r.stderr}"


def _check_complete(out: Path, ref: Path) -> None:
    """Every frame once in the journal, trajectory and metrics (as in the uninterrupted run
    ``ref``), every .rrd of ``out`` verifies and the recording holds each frame's image once."""
    recs = [json.loads(line) for line in (out / "per_frame.jsonl").read_text().splitlines()]
    assert [r["index"] for r in recs] == list(range(FRAMES))
    ref_recs = [json.loads(line) for line in (ref / "per_frame.jsonl").read_text().splitlines()]
    assert [r["name"] for r in recs] == [r["name"] for r in ref_recs]
    assert [r["pose"] for r in recs] == [r["pose"] for r in ref_recs]
    assert _tum(out / "trajectory.tum") == _tum(ref / "trajectory.tum")  # names and poses
    assert _tum(out / "groundtruth.tum") == _tum(ref / "groundtruth.tum")
    m, mref = json.loads((out / "metrics.json").read_text()), json.loads((ref / "metrics.json").read_text())
    assert m["frames"] == FRAMES and m["frames_skipped"] == 0 and m["interrupted"] is False and "error" not in m
    for k in ("ate_rmse_m", "mask_f1", "mask_frames", "mask_pixel_scores", "tracking_failures"):
        assert m[k] == mref[k], k
    rrds = sorted(out.glob("*.rrd"))
    assert rrds == sorted(recording_files(out)) and len(rrds) >= 2
    seen: Counter[int] = Counter()
    for p in rrds:
        _verify(p)
        seen.update(list(reader.read_images(p, RGB)))
    assert sorted(seen) == list(range(FRAMES)) and set(seen.values()) == {1}, seen


@pytest.fixture
def reference(tmp_path) -> Path:
    out = tmp_path / "reference"
    base = build_config(
        source="plane", plugins=["tests.plugins.probe"], detectors=["probe"], odometry="probe_odometry", writers=["map_ply"], out=out, source_options={"frames": FRAMES}, guard={"enabled": False}
    )
    assert runner.run(base).metrics["frames"] == FRAMES
    return out


def test_kill_9_and_ctrl_c_at_random_frames_then_resume(tmp_path, reference):
    """kill -9, resume, kill -9, resume, Ctrl-C, resume, kill -9, resume: the run finishes with
    every frame exactly once; resuming the finished run changes nothing."""
    out = tmp_path / "run"
    rng = random.Random(21)
    points = sorted(rng.sample(range(3, FRAMES - 8), 4))
    signals = [signal.SIGKILL, signal.SIGKILL, signal.SIGINT, signal.SIGKILL]
    args = ["run", *RUN, "--out", str(out)]
    for lines, sig in zip(points, signals):
        before = _journal_lines(out)
        r = _run_until(args, out, lines, sig)
        assert r.returncode == (-9 if sig == signal.SIGKILL else 130), r.stdout
        assert "Traceback" not in r.stdout, r.stdout
        assert _journal_lines(out) >= before  # nothing journaled is lost
        if sig == signal.SIGINT:
            m = json.loads((out / "metrics.json").read_text())
            assert m["interrupted"] is True and m["frames"] == _journal_lines(out)
        args = ["run", "--out", str(out), "--resume"]
    r = _run_until(args, out, 0, None)
    assert r.returncode == 0, r.stdout
    _check_complete(out, reference)
    # a finished run: resuming says so and changes nothing
    files = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    r = _run_until(args, out, 0, None)
    assert r.returncode == 0 and "finished" in r.stdout and "nothing to resume" in r.stdout, r.stdout
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == files


def test_resume_after_a_kill_that_cut_the_journal_and_the_recording(tmp_path, reference):
    """A kill that cut the journal's last line and the recording's last message, before
    trajectory.tum and metrics.json were written: the resume rebuilds them from the journal."""
    out = tmp_path / "run"
    cfg = dict(source="plane", plugins=["tests.plugins.probe"], detectors=["probe"], odometry="probe_odometry", writers=["map_ply"], out=out, recording={"batch_frames": 5}, guard={"enabled": False})
    runner.run(build_config(**cfg, source_options={"frames": 30}))
    lines = (out / "per_frame.jsonl").read_text().splitlines(keepends=True)
    (out / "per_frame.jsonl").write_text("".join(lines[:20]) + lines[20][: len(lines[20]) // 2])  # frame 20 cut
    rrd = out / "recording.rrd"
    data = rrd.read_bytes()
    off, last = 12, 12  # rerun's stream header, then messages: kind and length (u64 each), payload
    while True:
        kind, length = struct.unpack_from("<QQ", data, off)
        if kind == 0:  # the end of the stream, and the footer
            break
        last, off = off, off + 16 + length
    rrd.write_bytes(data[: last + 16 + (off - last - 16) // 2])  # the last data message cut in half
    for name in ("trajectory.tum", "groundtruth.tum", "metrics.json"):
        (out / name).unlink()
    s = runner.run(build_config(**cfg, source_options={"frames": FRAMES}), resume=True)
    assert s.metrics["resumed_from"] == 20 and s.metrics["frames"] == FRAMES
    _check_complete(out, reference)


def test_a_new_run_in_a_folder_drops_an_earlier_runs_resume_segments(tmp_path):
    """A fresh run (no --resume) into a folder an earlier, resumed run used: its segments are
    the earlier run's, so they go, and the folder's recording is the new run's alone."""
    out = tmp_path / "run"
    cfg = dict(source="plane", plugins=["tests.plugins.probe"], detectors=["probe"], odometry="probe_odometry", writers=[], out=out, recording={"batch_frames": 5})
    runner.run(build_config(**cfg, source_options={"frames": 10}))
    runner.run(build_config(**cfg, source_options={"frames": 14}), resume=True)
    assert [p.name for p in recording_files(out)] == ["recording.rrd", "recording.resume-1.rrd"]
    runner.run(build_config(**cfg, source_options={"frames": 6}))
    assert [p.name for p in recording_files(out)] == ["recording.rrd"]
    from semslam.recording import read_images

    assert sorted(read_images(out, RGB)) == list(range(6))
