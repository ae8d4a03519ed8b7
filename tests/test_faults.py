"""Fault injection with real files and real processes: bad results folders, two runs on one
folder, a full disk, plugins that raise, return garbage or exit, a source with no good frame."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .conftest import REPO

PLANE = ["plane", "--plugin", "tests.plugins.probe", "--detector", "probe", "--odometry", "probe_odometry", "--writers", "map_ply", "--no-record"]


def semslam(*args, timeout: float = 120, env: dict | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "semslam.apps.cli", "run", *map(str, args)]
    return subprocess.run(cmd, cwd=REPO, env={**os.environ, "COLUMNS": "400", **(env or {})}, capture_output=True, text=True, timeout=timeout)


def _lines(p: Path) -> list[str]:
    return [l for l in p.read_text().splitlines() if l and not l.startswith("#")]


def _error(r: subprocess.CompletedProcess) -> str:
    lines = [l for l in r.stderr.splitlines() if l.startswith("error:")]
    assert lines, r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    return lines[-1]


@pytest.fixture(scope="module")
def tum_src(tmp_path_factory) -> Path:
    """A small synthetic TUM folder with ground-truth masks/, written by ``semslam synth``."""
    out = tmp_path_factory.mktemp("src") / "rgbd_dataset_freiburg1_synth"
    r = subprocess.run([sys.executable, "-m", "semslam.apps.cli", "synth", str(out), "--frames", "6", "--width", "160", "--height", "120"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert len(list((out / "masks").glob("*.png"))) == 6
    return out


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# -- results folders ------------------------------------------------------------------------------


def test_out_equal_to_the_source_folder_is_refused_and_the_source_left_alone(tum_src):
    before = _snapshot(tum_src)
    r = semslam(tum_src, "--out", tum_src, "--save-masks", "--detector", "none", "--odometry", "ground_truth", "--no-record")
    assert r.returncode == 2
    assert "the source folder" in _error(r)
    assert _snapshot(tum_src) == before  # masks/ byte for byte, and nothing added


def test_out_inside_the_source_folder_is_refused(tum_src):
    r = semslam(tum_src, "--out", tum_src / "results", "--detector", "none", "--odometry", "ground_truth", "--no-record")
    assert r.returncode == 2 and "inside the source folder" in _error(r)
    assert not (tum_src / "results").exists()


def test_out_an_existing_file_under_a_file_or_the_root_is_refused(tmp_path):
    f = tmp_path / "notes.txt"
    f.write_text("keep me\n")
    for out, said in ((f, "an existing file"), (f / "run", "is a file, not a folder"), ("/", "the root folder")):
        r = semslam(*PLANE, "--frames", "2", "--out", out)
        assert r.returncode == 2, r.stderr
        assert said in _error(r)
    assert f.read_text() == "keep me\n"


def test_the_home_folder_is_refused(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    r = semslam(*PLANE, "--frames", "2", "--out", home, env={"HOME": str(home)})
    assert r.returncode == 2 and "the home folder" in _error(r)
    assert list(home.iterdir()) == []


def test_a_second_run_on_a_busy_folder_fails_at_once_naming_the_first(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "semslam.apps.cli", "run", *PLANE, "--plugin", "tests.plugins.slow", "--frames", "400", "--out", str(out)]
    first = subprocess.Popen(cmd, cwd=REPO, env={**os.environ, "SEMSLAM_TEST_FRAME_S": "0.2"}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.time() + 90
        while time.time() < deadline and not (out / "per_frame.jsonl").is_file():
            time.sleep(0.1)
        assert (out / ".semslam.lock").is_file(), first.communicate(timeout=5)[0].decode()
        t = time.perf_counter()
        r = semslam(*PLANE, "--frames", "2", "--out", out)
        assert r.returncode == 2
        msg = _error(r)
        assert "in use by another semslam run" in msg and f"process {first.pid}" in msg
        assert time.perf_counter() - t < 30
    finally:
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=60)
    assert first.returncode == 130
    assert not (out / ".semslam.lock").exists() and not (out / ".semslam.reserve").exists()
    json.loads((out / "metrics.json").read_text())


def test_a_lock_file_left_by_a_dead_process_is_taken_over(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True).stdout.strip()
    (out / ".semslam.lock").write_text(json.dumps({"pid": int(dead), "host": os.uname().nodename, "started": "earlier"}) + "\n")
    r = semslam(*PLANE, "--frames", "3", "--out", out)
    assert r.returncode == 0, r.stderr
    assert len(_lines(out / "trajectory.tum")) == 3 and not (out / ".semslam.lock").exists()


def test_a_full_disk_is_a_clear_error_and_what_was_written_stays_valid(tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    m = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if m.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {m.stderr.strip() or m.returncode}")
    try:
        out = mnt / "run"
        # no map writers: the kernel's own files fill the disk (per_frame.jsonl grows with every frame)
        args = [a if a != "map_ply" else "" for a in PLANE]
        r = semslam(*args, "--frames", "3000", "--out", out, timeout=300)
        assert r.returncode == 2, r.stderr[-3000:]
        msg = _error(r)
        assert msg.startswith(f"error: {out}: no space left on device while writing"), msg
        assert msg.rsplit(" ", 1)[1] in ("per_frame.jsonl", "trajectory.tum", "groundtruth.tum", "metrics.json"), msg
        metrics = json.loads((out / "metrics.json").read_text())
        journal = (out / "per_frame.jsonl").read_text().split("\n")
        done = [json.loads(l) for l in journal[:-1]]  # every complete line is a frame's record
        assert len(done) > 10
        assert len(_lines(out / "trajectory.tum")) == metrics["frames"] and abs(metrics["frames"] - len(done)) <= 1  # the frame the disk filled in may be in one of them
        assert "no space left" in metrics["error"].lower() or "errno 28" in metrics["error"].lower()
        assert not (out / ".semslam.lock").exists() and not (out / ".semslam.reserve").exists()
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


# -- plugins --------------------------------------------------------------------------------------

ODOMETRY = '''
import numpy as np
from semslam import PoseEstimate, hookimpl


class Bad:
    """Ground truth for frames 0-2, then {what}."""

    name = "bad_odometry"

    def __init__(self, options):
        pass

    @hookimpl
    def semslam_estimate_pose(self, frame, static_mask, ctx):
        T = frame.gt_pose.copy()
        if frame.index >= 3:
{body}
        return PoseEstimate(frame.timestamp, T, self.name)


@hookimpl
def semslam_register_odometry():
    return [Bad]
'''

DETECTOR = '''
import numpy as np
from semslam import DynamicMask, hookimpl


class Bad:
    """Nothing dynamic for frames 0-2, then {what}."""

    name = "bad_detector"

    def __init__(self, options):
        pass

    @hookimpl
    def semslam_detect_dynamic(self, frame, ctx):
        mask = np.zeros(frame.shape, bool)
        if frame.index >= 3:
{body}
        return DynamicMask(self.name, mask)

    @hookimpl
    def semslam_update_map(self, frame, pose, static_mask, ctx):
        if frame.index >= 3 and {exit_in_map}:
            import sys

            sys.exit(0)


@hookimpl
def semslam_register_detectors():
    return [Bad]
'''

CASES = {
    "raises": ("detector", "raises", "            raise RuntimeError('the model file is gone')", "semslam_detect_dynamic", "raised RuntimeError: the model file is gone"),
    "nan_pose": ("odometry", "a NaN pose", "            T[1, 3] = np.nan", "semslam_estimate_pose", "NaN"),
    "non_rigid_pose": ("odometry", "a scaled pose", "            T[:3, :3] *= 1.5", "semslam_estimate_pose", "not rigid"),
    "wrong_shape_mask": (
        "detector",
        "a mask of the wrong shape",
        "            mask = np.zeros((frame.shape[0] // 2, frame.shape[1]), bool)",
        "semslam_detect_dynamic",
        "shape 60 x 160, expected 120 x 160",
    ),
    "sys_exit": ("detector", "sys.exit(0) from its map update", "            pass", "semslam_update_map", "called sys.exit(0)"),
}


@pytest.mark.parametrize("case", sorted(CASES) + ["raises+lookahead"])
def test_a_failing_plugin_stops_the_run_naming_it_and_keeps_the_frames_before(tmp_path, case):
    # "+lookahead": the frames before the failing one are still waiting for the guard's
    # look-ahead (guard.lookahead 3) when the detector fails: they are finished first
    case, _, ahead = case.partition("+")
    kind, what, body, hook, said = CASES[case]
    src = (ODOMETRY if kind == "odometry" else DETECTOR).format(what=what, body=body, exit_in_map=case == "sys_exit")
    plugin = tmp_path / f"bad_{case}.py"
    plugin.write_text(src)
    args = ["plane", "--plugin", "tests.plugins.probe", "--plugin", plugin, "--writers", "map_ply", "--no-record", "--frames", "8", "--out", tmp_path / "out"]
    args += ["--odometry", "bad_odometry", "--detector", "probe"] if kind == "odometry" else ["--odometry", "probe_odometry", "--detector", "probe,bad_detector"]
    r = semslam(*args, env={"SEMSLAM_GUARD__LOOKAHEAD": "3"} if ahead else None)
    assert r.returncode == 2, r.stderr
    msg = _error(r)
    assert f"bad_{kind}" in msg and hook in msg and "frame 0.100000" in msg and said in msg, msg
    out = tmp_path / "out"
    assert [l.split()[0] for l in _lines(out / "trajectory.tum")] == ["0.000000", "0.033333", "0.066667"]
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 3 and hook in m["error"]
    assert len((out / "per_frame.jsonl").read_text().splitlines()) == 3


def test_a_run_in_which_every_frame_is_bad_exits_2(tmp_path, tum_src):
    src = tmp_path / "rgbd_dataset_freiburg1_broken"
    shutil.copytree(tum_src, src)
    for p in (src / "rgb").glob("*.png"):
        p.write_bytes(b"\x89PNG not really")
    r = semslam(src, "--detector", "none", "--odometry", "ground_truth", "--no-record", "--out", tmp_path / "out")
    assert r.returncode == 2, r.stderr
    assert "no frame processed" in _error(r) and "6 frames were unreadable" in _error(r)


def test_a_bug_is_exit_status_1_with_one_line_and_a_traceback_with_verbose(tmp_path):
    plugin = tmp_path / "buggy_writer.py"
    plugin.write_text("from semslam import hookimpl\n\n\n@hookimpl\ndef semslam_run_start(run):\n    raise ZeroDivisionError('a bug in the run start')\n")
    r = semslam(*PLANE, "--plugin", plugin, "--frames", "2", "--out", tmp_path / "o")
    assert r.returncode == 1, r.stderr
    assert "error: unexpected ZeroDivisionError: a bug in the run start" in r.stderr and "Traceback" not in r.stderr
    r = semslam(*PLANE, "--plugin", plugin, "--frames", "2", "--out", tmp_path / "o2", "--verbose")
    assert r.returncode == 1 and "Traceback" in r.stderr and "ZeroDivisionError" in r.stderr
