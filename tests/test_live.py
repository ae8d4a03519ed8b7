"""Live viewing: a run streams to a real viewer process as it goes (``--connect``, ``--serve``),
with every row its ``.rrd`` gets and the blueprint first; what cannot work stops the command
before the run with ``error: ...`` and exit status 2.

The viewer that receives is a real ``rerun --port P --save FILE`` (a gRPC server writing what it
gets to a file, no window); the runs are real ``semslam run`` processes on the synthetic sequence
at 160x120.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader
from typer.testing import CliRunner

from semslam import runner
from semslam.config import build_config
from semslam.recording import read_entities, read_images, read_recording_poses, read_recording_series, rerun_executable

REPO = Path(__file__).resolve().parents[1]
RERUN = rerun_executable()
SLOW = "tests.plugins.slow"
PROBE = "tests.plugins.probe"
#: the images a run records with the default detector
IMAGES = ("world/camera/image/rgb", "world/camera/image/dynamic/lk_vibe_rgbd", "world/camera/image/dynamic/fused", "world/camera/depth/image")

pytestmark = pytest.mark.skipif(RERUN is None, reason="needs the rerun executable")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _env(**extra: str) -> dict[str, str]:
    """The test's environment for a run: no SEMSLAM_* of the caller's, the synthetic sequence small."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SEMSLAM_")}
    env.update(SEMSLAM_SYNTHETIC__WIDTH="160", SEMSLAM_SYNTHETIC__HEIGHT="120", PYTHONUNBUFFERED="1")
    env.update(extra)
    return env


def _semslam(*args: str) -> list[str]:
    return [sys.executable, "-m", "semslam.apps.cli", *args]


def _run(*args: str, env: dict[str, str] | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(_semslam(*args), cwd=REPO, env=env or _env(), capture_output=True, text=True, timeout=timeout)


@dataclass
class Receiver:
    """A running ``rerun --port P --save FILE``."""

    port: int
    saved: Path
    process: subprocess.Popen
    log: Path

    @property
    def url(self) -> str:
        return f"rerun+http://127.0.0.1:{self.port}/proxy"

    def _signal(self, sig: int) -> None:
        try:
            os.killpg(self.process.pid, sig)  # the rerun command and the viewer binary it runs
        except ProcessLookupError:
            pass

    def kill(self) -> None:
        """Kill the receiver, its child processes included, and wait for it."""
        self._signal(signal.SIGKILL)
        self.process.wait(10)

    def stop(self) -> Path:
        """Stop it once what it received is on disk (Ctrl-C, as a user would); the saved stream
        as a ``.rrd`` with its footer (``rerun rrd merge``), for rerun's reader."""
        if self.process.poll() is None:
            size, stable = -1, 0
            deadline = time.monotonic() + 20
            while stable < 3 and time.monotonic() < deadline:  # nothing more arriving for 0.6 s
                now = self.saved.stat().st_size if self.saved.exists() else -1
                stable = stable + 1 if now == size else 0
                size = now
                time.sleep(0.2)
            self._signal(signal.SIGINT)
            try:
                self.process.wait(30)
            except subprocess.TimeoutExpired:
                self.kill()
        merged = self.saved.with_name(self.saved.stem + ".merged.rrd")
        if self.saved.exists() and not merged.exists():
            subprocess.run([RERUN, "rrd", "merge", str(self.saved), "-o", str(merged)], check=True, capture_output=True, timeout=120)
        return merged


@contextlib.contextmanager
def receiver(folder: Path) -> Iterator[Receiver]:
    """A real Rerun gRPC server on a free localhost port, saving what it receives."""
    folder.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    log = folder / "rerun.log"
    with open(log, "wb") as logf:
        # a session of its own: the rerun command may run the viewer binary as its child, and the
        # whole group must go when the test ends or kills it
        proc = subprocess.Popen(
            [RERUN, "--port", str(port), "--bind", "127.0.0.1", "--save", str(folder / "received.rrd")], stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True
        )
    r = Receiver(port, folder / "received.rrd", proc, log)
    try:
        deadline = time.monotonic() + 30
        while not _listening(port):
            assert proc.poll() is None, f"rerun exited: {log.read_text(errors='replace')}"
            assert time.monotonic() < deadline, f"rerun did not listen on {port}: {log.read_text(errors='replace')}"
            time.sleep(0.1)
        yield r
    finally:
        r.kill()


def _same_rows(recorded: Path, received: Path) -> dict[str, int]:
    """Assert that ``received`` holds every row of ``recorded``: the same entities and components,
    each image at the same frames with the same pixels, the same scalars and camera poses.
    Returns the frames per image entity."""
    ents_rec, ents_got = read_entities(recorded), read_entities(received)
    assert set(ents_got) == set(ents_rec), set(ents_got) ^ set(ents_rec)
    for e, comps in ents_rec.items():
        assert sorted(ents_got[e]) == sorted(comps), e
    counts = {}
    for e in IMAGES:
        want, got = read_images(recorded, e), read_images(received, e)
        assert want, e
        assert sorted(got) == sorted(want), (e, sorted(got), sorted(want))
        for fr in want:
            assert np.array_equal(got[fr], want[fr]), (e, fr)
        counts[e] = len(got)
    want_s, got_s = read_recording_series(recorded, ("metrics", "timings")), read_recording_series(received, ("metrics", "timings"))
    assert set(got_s) == set(want_s)
    for k, s in want_s.items():
        assert np.array_equal(got_s[k].frames, s.frames) and np.allclose(got_s[k].values, s.values, equal_nan=True), k
    for a, b in zip(read_recording_poses(recorded, "world/camera"), read_recording_poses(received, "world/camera")):
        assert np.allclose(a, b)
    return counts


def _blueprint_comes_first(raw: Path) -> bool:
    """The stream as it arrived (``rerun rrd print``) opens with the blueprint's store."""
    out = subprocess.run([RERUN, "rrd", "print", str(raw)], capture_output=True, text=True, timeout=120).stdout
    first = re.search(r"StoreInfo \{\s*store_id: StoreId\(\s*(\w+)", out)
    return first is not None and first.group(1) == "Blueprint"


# -- --connect ------------------------------------------------------------------------------


def test_connect_streams_every_row_of_the_rrd_and_the_blueprint_first(tmp_path):
    frames = 9
    with receiver(tmp_path / "viewer") as viewer:
        r = _run("run", "synthetic", "--frames", str(frames), "--writers", "map_ply", "--out", str(tmp_path / "run"), "--connect", viewer.url, env=_env(SEMSLAM_RECORDING__BATCH_FRAMES="4"))
        assert r.returncode == 0, r.stderr
        assert f"streaming live to {viewer.url}" in r.stderr
        received = viewer.stop()
    recorded = tmp_path / "run" / "recording.rrd"
    counts = _same_rows(recorded, received)
    assert counts["world/camera/image/rgb"] == frames and counts["world/camera/image/dynamic/fused"] == frames
    assert counts["world/camera/depth/image"] == len(range(0, frames, 3))
    # the blueprint arrived, first
    assert [b.application_id for b in RrdReader(str(received)).blueprints()] == ["semslam"]
    assert RrdReader(str(recorded)).blueprints()
    assert _blueprint_comes_first(viewer.saved)


def test_connect_through_the_config_and_runner_run_without_the_file(tmp_path, monkeypatch):
    """``SEMSLAM_RECORDING__*`` and :func:`semslam.runner.run`; ``recording.file: false`` streams only."""
    with receiver(tmp_path / "viewer") as viewer:
        monkeypatch.setenv("SEMSLAM_RECORDING__LIVE", "connect")
        monkeypatch.setenv("SEMSLAM_RECORDING__CONNECT_URL", str(viewer.port))  # a port stands for rerun+http://127.0.0.1:PORT/proxy
        cfg = build_config(source="plane", detectors=["probe"], writers=[], plugins=[PROBE], out=tmp_path / "a", source_options={"frames": 5})
        assert (cfg.recording.live, cfg.recording.connect_url) == ("connect", viewer.url)
        urls: list[str] = []
        runner.run(cfg, on_live=urls.append)
        assert urls == [viewer.url]
        monkeypatch.setenv("SEMSLAM_RECORDING__FILE", "false")
        cfg = build_config(source="plane", detectors=["probe"], writers=[], plugins=[PROBE], out=tmp_path / "b", source_options={"frames": 5})
        runner.run(cfg)
        assert not (tmp_path / "b" / "recording.rrd").exists()
        assert (tmp_path / "b" / "trajectory.tum").exists()
        received = viewer.stop()
    # both runs arrived: the first as its file has it, the second as well
    stores = {s.recording_id for s in RrdReader(str(received)).recordings()}
    assert stores == {"a", "b"}, stores
    assert sorted(read_images(tmp_path / "a" / "recording.rrd", "world/camera/image/rgb")) == list(range(5))


def test_a_viewer_lost_during_the_run_costs_only_the_live_view(tmp_path):
    frames = 14
    out = tmp_path / "run"
    with receiver(tmp_path / "viewer") as viewer:
        proc = subprocess.Popen(
            _semslam("run", "synthetic", "--frames", str(frames), "--writers", "map_ply", "--out", str(out), "--plugin", SLOW, "--connect", viewer.url),
            cwd=REPO,
            env=_env(SEMSLAM_RECORDING__BATCH_FRAMES="2", SEMSLAM_TEST_FRAME_S="0.3"),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        deadline = time.monotonic() + 120
        while not (out / "per_frame.jsonl").exists() or len((out / "per_frame.jsonl").read_text().splitlines()) < 4:
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.2)
        viewer.kill()  # the viewer goes away mid-run
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=240)
        tail_s = time.monotonic() - t0
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    assert sorted(read_images(out / "recording.rrd", "world/camera/image/rgb")) == list(range(frames))
    assert sorted(read_images(out / "recording.rrd", "world/camera/image/dynamic/fused")) == list(range(frames))
    assert tail_s < 120, tail_s  # no wait without end for the viewer that is gone


def test_connect_where_nothing_listens_is_an_error_before_the_run(tmp_path):
    port = _free_port()
    t0 = time.monotonic()
    r = _run("run", "synthetic", "--frames", "2", "--out", str(tmp_path / "run"), "--connect", f"rerun+http://127.0.0.1:{port}/proxy")
    assert r.returncode == 2, r.stderr
    assert "error:" in r.stderr and "nothing listens" in r.stderr and "rerun --serve-grpc" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "run").exists()  # nothing ran
    assert time.monotonic() - t0 < 60


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a window needs no DISPLAY off Linux")
def test_spawn_without_a_display_suggests_serve(tmp_path):
    env = {k: v for k, v in _env().items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = _run("run", "synthetic", "--frames", "2", "--out", str(tmp_path / "run"), "--spawn", env=env)
    assert r.returncode == 2, r.stderr
    text = " ".join(r.stderr.split())
    assert "error:" in text and "needs a display" in text and "--serve" in text
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("flags", [["--spawn", "--serve"], ["--connect", "--serve"], ["--spawn", "--connect"]])
def test_live_flags_are_mutually_exclusive(tmp_path, flags):
    from semslam.apps.cli import app

    r = CliRunner().invoke(app, ["run", "synthetic", "--out", str(tmp_path / "run"), *flags])
    assert r.exit_code == 2, r.output
    assert "error:" in r.output and "mutually exclusive" in " ".join(r.output.split())
    assert not (tmp_path / "run").exists()


def test_a_viewer_url_without_connect_is_named(tmp_path):
    from semslam.apps.cli import app

    r = CliRunner().invoke(app, ["run", "rerun+http://127.0.0.1:9/proxy", "--out", str(tmp_path / "run")])
    assert r.exit_code == 2 and "--connect" in r.output


def test_live_options_are_checked():
    from semslam.errors import ConfigError

    for bad in ({"live": "window"}, {"connect_url": "http://127.0.0.1:9876/proxy"}, {"enabled": False, "live": "serve"}, {"file": False}):
        with pytest.raises(ConfigError):
            build_config(recording=bad)
    assert build_config(recording={"live": "off"}).recording.live is None


# -- --serve --------------------------------------------------------------------------------


@dataclass
class _Lines:
    """A process's stderr, read on a thread as it comes."""

    lines: list[str] = field(default_factory=list)

    def follow(self, stream) -> None:
        def read() -> None:
            for line in stream:
                self.lines.append(line)

        threading.Thread(target=read, daemon=True).start()

    def find(self, pattern: str) -> re.Match | None:
        for line in list(self.lines):
            m = re.search(pattern, line)
            if m:
                return m
        return None


def _missing_browser() -> str | None:
    from semslam.apps.viewer import browser_available

    return browser_available()


@pytest.mark.browser
@pytest.mark.skipif(_missing_browser() is not None, reason=f"needs Chromium and playwright: {_missing_browser()}")
def test_serve_shows_the_run_in_the_web_viewer_while_it_runs(tmp_path):
    from semslam.apps.viewer import open_page

    frames = 150
    out = tmp_path / "run"
    env = _env(SEMSLAM_RECORDING__GRPC_PORT="0", SEMSLAM_RECORDING__WEB_PORT="0", SEMSLAM_RECORDING__BATCH_FRAMES="1", SEMSLAM_TEST_FRAME_S="0.3")
    proc = subprocess.Popen(
        _semslam("run", "synthetic", "--frames", str(frames), "--writers", "map_ply", "--out", str(out), "--plugin", SLOW, "--serve"),
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    err = _Lines()
    err.follow(proc.stderr)
    try:
        deadline = time.monotonic() + 120
        while (m := err.find(r"serving the live web viewer at (http://\S+)")) is None:
            assert proc.poll() is None, "".join(err.lines)
            assert time.monotonic() < deadline, "".join(err.lines)
            time.sleep(0.2)
        url = m.group(1) + "&renderer=webgl"
        assert re.match(r"http://127\.0\.0\.1:\d+/\?url=rerun%2Bhttp%3A%2F%2F127\.0\.0\.1%3A\d+%2Fproxy", url), url
        seen: dict[str, object] = {}
        with open_page(url, (640, 400)) as page:
            page.wait_started(120)
            deadline = time.monotonic() + 150
            while True:
                assert proc.poll() is None, f"the run ended before the viewer saw it: {seen}"
                st = page.state()
                rec = st.recording()
                tl = rec.timelines.get("frame") if rec is not None else None
                if tl is not None and tl.end is not None and tl.end >= 3 and st.views:
                    seen = {"frame_end": tl.end, "views": [v.name for v in st.views], "entities": page.entities(rec.store_id)}
                    break
                assert time.monotonic() < deadline, f"no frames in the viewer: {st} {page.console_tail()}"
                page.page.wait_for_timeout(500)
            running = proc.poll() is None
        assert running, "the run had ended"
        assert "RGB + fused dynamic mask" in seen["views"], seen  # the run's blueprint
        assert "world/camera/image/rgb" in seen["entities"], seen
        done = len((out / "per_frame.jsonl").read_text().splitlines())
        assert done < frames, done
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # Ctrl-C: the run stops after this frame and writes its results
            try:
                proc.wait(120)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
    # the interrupted run still wrote its recording, every frame it did
    done = len((out / "per_frame.jsonl").read_text().splitlines())
    assert sorted(read_images(out / "recording.rrd", "world/camera/image/rgb")) == list(range(done))
