"""Per-frame cost of dynamic rejection on one core: a detector, the mask-blind motion and the mask guard.

For each detector set the frames of a sequence (640 x 480 by default) are read first, then each
frame goes through the motion estimate (``motion``, semslam.motion), the detectors (``detect``),
the guard's check (``guard``, semslam.guard) and the edge snap of its mask (``refine``,
semslam.refine), one thread for OpenCV and BLAS. A detector
that takes the motion (``lk_vibe_rgbd``: its tracks and rigid motion, ``shared_motion``) gets
it, as in the pipeline. Printed: the median and 90th percentile of each part and of their sum,
in CPU milliseconds of the thread (``time.thread_time``: what a frame costs the core, whatever
else the machine runs), the first ``--skip`` frames left out; and the guard's mask: pixels per
frame and the frames with any (on a static sequence, such as the 7-Scenes folders, every masked
pixel is a false alarm), and, where the source has ground-truth poses, the mask-blind motion's
frame-to-frame error against them.

Examples::

    python benchmarks/bench_guard.py
    python benchmarks/bench_guard.py --detectors lk_vibe,lk_vibe_rgbd --source ../shared/data/7scenes_000-099 --frames 100 --skip 0
    python benchmarks/bench_guard.py --detectors lk_vibe_rgbd --source ../shared/data/7scenes_000-099 --frames 50 --stride 2 --skip 0
"""

from __future__ import annotations

import argparse
import inspect
import os
import statistics
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from tables import markdown_table  # noqa: E402


def _pct(values: list[float], q: float) -> float:
    v = sorted(values)
    return v[min(len(v) - 1, int(round(q * (len(v) - 1))))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--source", default="synthetic", help="a TUM folder, a bag, or synthetic (default)")
    ap.add_argument("--detectors", default="lk_vibe_rgbd,lk_vibe", help="detector sets, comma separated, '+' fuses (default lk_vibe_rgbd,lk_vibe)")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--skip", type=int, default=5, help="frames left out of the figures (start-up)")
    ap.add_argument("--stride", type=int, default=1, help="take every N-th frame of the source (a camera N times as fast; default 1)")
    ap.add_argument("--size", default="640x480", help="synthetic frame size WxH (default 640x480)")
    a = ap.parse_args(argv)

    import cv2
    import numpy as np

    from semslam.config import RunConfig
    from semslam.guard import MaskGuard
    from semslam.pipeline import _motion_gap, open_source
    from semslam.refine import snap_to_depth
    from semslam.registry import Registry, get_plugin_manager

    cv2.setNumThreads(1)
    w, _, h = a.size.partition("x")
    if a.stride < 1:
        ap.error("--stride must be at least 1")
    cfg = RunConfig(source=a.source, synthetic={"width": int(w), "height": int(h)}, source_options={"frames": a.frames * a.stride})
    reg = Registry(get_plugin_manager(cfg.plugins))
    src = open_source(a.source, reg, cfg)
    frames = [src.frame(i) for i in range(0, min(a.frames * a.stride, len(src)), a.stride)]
    rows: list[list[str]] = []
    motion_line = None  # the mask-blind motion is the same for every detector set: reported once
    for dets in [d.split("+") for d in a.detectors.split(",") if d]:
        detectors = [reg.create("detector", d, cfg.component_options(d)) for d in dets]
        sharing = ["motion" in inspect.signature(d.detect).parameters for d in detectors]  # lk_vibe_rgbd takes the motion's tracks, as in the pipeline
        guard = MaskGuard(cfg.guard)
        parts: dict[str, list[float]] = {"detect": [], "motion": [], "guard": [], "refine": [], "total": []}
        masked, step_err, last_gt = [], [], None
        for i, f in enumerate(frames):
            t0 = time.thread_time()
            m = guard.observe(f, f.gt_pose if f.gt_pose is not None else np.eye(4))
            t1 = time.thread_time()
            mask = np.zeros(f.shape, bool)
            for d, shares in zip(detectors, sharing):
                mask |= d.detect(f.rgb, f.depth, f.intrinsics, m) if shares else d.detect(f.rgb, f.depth, f.intrinsics)
            t2 = time.thread_time()
            decision = guard.check(f, mask, m)
            t3 = time.thread_time()
            snapped = snap_to_depth(decision.mask, f.depth, cfg.refine).mask if decision.checked else decision.mask
            t4 = time.thread_time()
            if i >= a.skip:
                for k, v in (("motion", t1 - t0), ("detect", t2 - t1), ("guard", t3 - t2), ("refine", t4 - t3), ("total", t4 - t0)):
                    parts[k].append(v * 1e3)
                masked.append(int(snapped.sum()))
                if m.ok and last_gt is not None and f.gt_pose is not None:
                    step_err.append(_motion_gap(last_gt, f.gt_pose, m.T_prev_cur)[0] * 1e3)  # the estimated step against the true one
            last_gt = f.gt_pose
        row = ["+".join(dets), f"{f.shape[1]}x{f.shape[0]}"]
        for k in ("detect", "motion", "guard", "refine", "total"):
            row.append(f"{statistics.median(parts[k]):.1f} / {_pct(parts[k], 0.9):.1f}")
        row += [f"{statistics.mean(masked):.0f}", f"{sum(x > 0 for x in masked)} of {len(masked)}"]
        rows.append(row)
        if step_err and motion_line is None:
            motion_line = f"mask-blind motion against ground truth, translation error of the frame-to-frame step: median {statistics.median(step_err):.2f} mm, 90th percentile {_pct(step_err, 0.9):.2f} mm ({len(step_err)} steps)"
        print(f"# {'+'.join(dets)}: {len(parts['total'])} frames", file=sys.stderr, flush=True)
    every = f", {len(frames)} of them {a.stride} frames apart" if a.stride > 1 else ""
    print(f"## {src.description}{every}: CPU ms per frame on one thread, median / 90th percentile\n")
    print(markdown_table(rows, ["detectors", "size", "detect", "motion", "guard", "refine", "total", "masked px / frame", "frames masked"]))
    if motion_line:
        print(f"\n{motion_line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
