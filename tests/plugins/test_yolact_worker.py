"""The yolact detector's segmentation worker: same instances as on the spot, in frame order,
errors named by frame, nothing left running after a run."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from semslam import hookimpl
from semslam.config import SyntheticOptions, build_config
from semslam.errors import PluginError
from semslam.pipeline import Pipeline
from semslam.sim import SyntheticSequence
from semslam_plugins.yolact import YolactDetector
from semslam_plugins.yolact.detect import resolve_precision

SIZE = {"width": 320, "height": 240}


def worker_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("semslam-yolact")]


@pytest.fixture(scope="module")
def frames():
    seq = SyntheticSequence(SyntheticOptions(seed=3, frames=5, people=2, **SIZE))
    return [seq.frame(i) for i in range(len(seq))]


def same(a, b) -> bool:
    return len(a) == len(b) and all(x.class_name == y.class_name and x.score == y.score and x.box == y.box and np.array_equal(x.mask, y.mask) for x, y in zip(a, b))


class Grab:
    """Keeps every frame's instances."""

    name = "grab"

    def __init__(self) -> None:
        self.instances: list[list] = []

    @hookimpl
    def semslam_frame_done(self, result, ctx):
        self.instances.append(list(result.instances))


def _pipeline(tmp_path, worker: bool, frames: int = 5) -> tuple[Pipeline, Grab]:
    cfg = build_config(
        None,
        source="synthetic",
        detectors=["yolact"],
        odometry="ground_truth",
        writers=[],
        out=tmp_path / f"worker_{worker}",
        synthetic={"seed": 3, "frames": frames, "people": 2, **SIZE},
        recording={"enabled": False},
        components={"yolact": {"device": "cpu", "worker": worker, "threads": 1}},
    )
    grab = Grab()
    return Pipeline(cfg, observers=[grab]), grab


def test_the_worker_gives_the_instances_of_the_synchronous_path(tmp_path):
    runs = {}
    for worker in (True, False):
        pipe, grab = _pipeline(tmp_path, worker)
        summary = pipe.run()
        runs[worker] = grab.instances
        want = {"worker": worker, "precision": resolve_precision("auto", "cpu"), "input_size": 320, "frames_segmented": 5}
        assert summary.metrics["yolact"] == {**want, "network_ms_per_frame": summary.metrics["yolact"]["network_ms_per_frame"]}
        assert not worker_threads()  # shut down at run end
    assert len(runs[True]) == 5 and any(runs[True])
    assert all(same(a, b) for a, b in zip(runs[True], runs[False]))


def test_a_worker_error_names_the_frame_and_leaves_nothing_running(tmp_path):
    pipe, _ = _pipeline(tmp_path, True)
    det = pipe.detectors[0]
    real = det.predictor

    def predictor(rgb):  # the network fails on the third frame
        if predictor.calls == 2:
            raise RuntimeError("out of memory")
        predictor.calls += 1
        return real(rgb)

    predictor.calls = 0
    det.predictor = predictor
    with pytest.raises(PluginError, match=r"frame \S+ \(index 2\) on the worker thread failed: RuntimeError: out of memory") as e:
        pipe.run()
    assert pipe.source.frame(2).stamp_name in str(e.value)
    assert not worker_threads()
    assert (tmp_path / "worker_True" / "metrics.json").is_file()  # what was computed is still written


def test_frames_out_of_order_or_not_handed_over_are_segmented_on_the_spot(frames):
    ref = YolactDetector({"device": "cpu", "worker": False, "threads": 1})
    expected = [ref.instances(f) for f in frames]
    det = YolactDetector({"device": "cpu", "threads": 1})
    try:
        assert det.submit(frames[0]) and det.submit(frames[1]) and det.submit(frames[2])
        assert not det.submit(frames[2])  # handed over once
        assert same(det.semslam_segment(frames[2], None), expected[2])  # ahead of the others
        assert same(det.semslam_segment(frames[0], None), expected[0])  # dropped from the worker: on the spot
        assert same(det.semslam_segment(frames[1], None), expected[1])
        assert same(det.semslam_segment(frames[3], None), expected[3])  # never handed over
        copy = type(frames[4])(4, frames[4].timestamp, frames[4].rgb[::-1].copy(), frames[4].depth, frames[4].intrinsics)
        assert det.submit(frames[4])
        assert same(det.semslam_segment(copy, None), ref.instances(copy))  # another frame with that index: its own pixels
        assert not det._pending
    finally:
        det.close()
    assert not worker_threads()
    assert not det.submit(frames[0])  # closed: on the spot from now on
    assert same(det.semslam_segment(frames[0], None), expected[0])


def test_the_worker_holds_at_most_worker_ahead_frames(frames):
    det = YolactDetector({"device": "cpu", "threads": 1, "worker_ahead": 2})
    try:
        assert [det.submit(f) for f in frames[:3]] == [True, True, False]
        assert same(det.semslam_segment(frames[2], None), det.semslam_segment(frames[2], None))  # the third on the spot (cached)
    finally:
        det.close()
    off = YolactDetector({"device": "cpu", "threads": 1, "worker": False})
    assert not off.submit(frames[0]) and not worker_threads()
