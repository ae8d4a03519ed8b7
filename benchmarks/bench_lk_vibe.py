"""Speed and mask quality of lk_vibe against background-subtraction baselines.

On the same frames, in one run and on one thread: ``lk_vibe`` (LK compensation + ViBe+),
plain ViBe without motion compensation, OpenCV MOG2 and KNN, and BGSLibrary's ViBe (at the
same processing scale and at full size) when ``pybgs`` imports (``bash scripts/setup_pybgs.sh``). Prints per-frame time (thread CPU time and wall time) and the mask
precision / recall / F1 / IoU accumulated over the frames after ``--skip``.

    python benchmarks/bench_lk_vibe.py --source synthetic --frames 60
    python benchmarks/bench_lk_vibe.py --source pan --frames 120 --width 640 --height 480
    python benchmarks/bench_lk_vibe.py --source path/to/tum_folder_with_masks
    python benchmarks/bench_lk_vibe.py --seed 11 --people 2 --methods "lk_vibe, RGB-D" --lk-options '{"grow_cut_static": false}'

Sources: ``synthetic`` (the project's rendered dynamic rooms), ``pan`` (a crafted
textured pan with a moving square), or a TUM-layout folder with ``masks/`` (a folder
without masks is scored as fully static: only the false-positive rate is meaningful).
"""

from __future__ import annotations

import argparse
import json
import os
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from semslam.eval import MaskCounts  # noqa: E402
from semslam_plugins.lk_vibe import KNNDetector, LKViBeDetector, LKViBeRGBDDetector, MOG2Detector, PlainViBeDetector  # noqa: E402
from semslam_plugins.lk_vibe.pan import pan_sequence  # noqa: E402


def load_frames(args: argparse.Namespace) -> list[tuple]:
    """(rgb, gt_dynamic, depth or None, intrinsics or None) at ``--width x --height``."""
    size = (args.width, args.height)
    out: list[tuple] = []
    if args.source == "pan":
        s = args.width / 640
        for f in pan_sequence(frames=args.frames, width=args.width, height=args.height, square=int(106 * s), pan=(10 * s, 3.2 * s), square_velocity=(-8 * s, 6 * s), seed=args.seed):
            out.append((f.rgb, f.gt_dynamic, None, None))
        return out
    if args.source == "synthetic":
        from semslam.config import SyntheticOptions
        from semslam.sim import SyntheticSequence

        frames = SyntheticSequence(SyntheticOptions(seed=args.seed, frames=args.frames, width=args.width, height=args.height, people=args.people))
    else:
        from semslam.config import SourceOptions
        from semslam.datasets.tum import TumSequence

        frames = TumSequence(args.source, SourceOptions(frames=args.frames))
    for f in frames:
        rgb, gt = f.rgb, f.gt_dynamic if f.gt_dynamic is not None else np.zeros(f.rgb.shape[:2], bool)
        depth, intr = f.depth, f.intrinsics
        if (rgb.shape[1], rgb.shape[0]) != size:
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
            gt = cv2.resize(gt.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool)
            depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
            intr = intr.scaled(*size)
        out.append((rgb, gt, depth, intr))
    return out


class _PyBGS:
    """BGSLibrary's ViBe (C++, plain ViBe, no motion compensation), at ``scale`` of the frame size."""

    name = "bgslibrary ViBe"

    def __init__(self, scale: float = 1.0) -> None:
        import tempfile

        import pybgs

        # BGSLibrary reads and writes ./config/<Algorithm>.xml: give it a scratch folder
        self._dir = tempfile.TemporaryDirectory(prefix="semslam-pybgs-")
        os.makedirs(os.path.join(self._dir.name, "config"))
        cwd = os.getcwd()
        os.chdir(self._dir.name)
        try:
            self.algo = pybgs.ViBe()
        finally:
            os.chdir(cwd)
        self.scale = scale

    def detect(self, rgb: np.ndarray) -> np.ndarray:
        h, w = rgb.shape[:2]
        img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        if self.scale != 1.0:
            img = cv2.resize(img, (max(8, round(w * self.scale)), max(8, round(h * self.scale))), interpolation=cv2.INTER_AREA)
        fg = self.algo.apply(img)
        if fg.ndim == 3:
            fg = fg.max(axis=2)
        if fg.shape != (h, w):
            fg = cv2.resize(fg, (w, h), interpolation=cv2.INTER_NEAREST)
        return fg > 0


class _WithDepth:
    """lk_vibe_rgbd given the depth and intrinsics of each frame (PnP parallax check, depth veto, depth growing)."""

    def __init__(self, detector: LKViBeRGBDDetector) -> None:
        self.detector = detector

    def detect(self, rgb: np.ndarray, depth=None, intrinsics=None) -> np.ndarray:
        return self.detector.detect(rgb, depth, intrinsics)


def methods(args: argparse.Namespace, has_depth: bool) -> list[tuple[str, object]]:
    out: list[tuple[str, object]] = []
    lk = {"process_scale": args.scale, **json.loads(args.lk_options)}
    if has_depth:
        out.append(("lk_vibe, RGB-D", _WithDepth(LKViBeRGBDDetector(lk))))
        # ViBe+ run on every frame although depth growing makes the mask (its masks in the recording)
        out.append(("lk_vibe, RGB-D, run_vibe=always", _WithDepth(LKViBeRGBDDetector({**lk, "run_vibe": "always"}))))
    out += [
        ("lk_vibe, RGB only", LKViBeDetector(lk)),
        ("ViBe, no compensation", PlainViBeDetector({"process_scale": args.scale})),
        ("OpenCV MOG2", MOG2Detector({"process_scale": args.scale})),
        ("OpenCV KNN", KNNDetector({"process_scale": args.scale})),
    ]
    try:
        out.append(("BGSLibrary ViBe", _PyBGS(args.scale)))
        out.append(("BGSLibrary ViBe, full size", _PyBGS(1.0)))
    except ImportError:
        print("(pybgs not installed: no BGSLibrary rows; bash scripts/setup_pybgs.sh adds it)")
    return out


def run(detector, frames, skip: int) -> dict[str, float]:
    counts = MaskCounts()
    cpu, wall = [], []
    for i, (rgb, gt, depth, intr) in enumerate(frames):
        c0, w0 = time.thread_time(), time.perf_counter()
        mask = detector.detect(rgb, depth, intr) if isinstance(detector, _WithDepth) else detector.detect(rgb)
        cpu.append(time.thread_time() - c0)
        wall.append(time.perf_counter() - w0)
        if i >= skip:
            counts.add(mask, gt)
    steady = slice(min(skip, len(frames) - 1), None)
    res = counts.scores()
    res["fp_rate"] = counts.fp / max(counts.fp + counts.tn, 1)  # share of static pixels marked dynamic
    res["cpu_ms"] = 1e3 * float(np.mean(cpu[steady]))
    res["wall_ms"] = 1e3 * float(np.median(wall[steady]))
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", default="synthetic", help="synthetic | pan | a TUM-layout folder with masks/")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--scale", type=float, default=0.5, help="process_scale of the detectors")
    ap.add_argument("--skip", type=int, default=10, help="frames left out of the scores (model warm-up)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--people", type=int, default=2, help="synthetic source: people walking")
    ap.add_argument("--lk-options", default="{}", help="JSON options of the lk_vibe rows, e.g. '{\"grow_cut_static\": false}'")
    ap.add_argument("--methods", default="", help="';'-separated prefixes of the rows to run (default: all), e.g. 'lk_vibe, RGB-D;OpenCV'")
    args = ap.parse_args()

    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    frames = load_frames(args)
    load_s = time.perf_counter() - t0
    dyn = float(np.mean([f[1].mean() for f in frames]))
    has_depth = all(f[2] is not None for f in frames)
    print(f"source {args.source}: {len(frames)} frames {args.width}x{args.height} (loaded in {load_s:.1f} s), dynamic pixels {100 * dyn:.1f}%")
    print(f"single thread (cv2.setNumThreads(1)), process_scale {args.scale}, scores over frames {args.skip}..{len(frames) - 1}")
    print("CPU ms/frame is the thread's CPU time (one core); wall ms is the median wall time\n")
    header = f"{'method':32s} {'CPU ms/frame':>12s} {'fps (CPU)':>9s} {'wall ms':>8s} {'precision':>9s} {'recall':>7s} {'F1':>6s} {'IoU':>6s} {'FP rate':>8s}"
    print(header)
    print("-" * len(header))
    wanted = [m.strip() for m in args.methods.split(";") if m.strip()]
    for name, det in methods(args, has_depth):
        if wanted and not any(name.startswith(w) for w in wanted):
            continue
        r = run(det, frames, args.skip)
        print(f"{name:32s} {r['cpu_ms']:12.2f} {1e3 / r['cpu_ms']:9.1f} {r['wall_ms']:8.2f} {r['precision']:9.3f} {r['recall']:7.3f} {r['f1']:6.3f} {r['iou']:6.3f} {100 * r['fp_rate']:7.2f}%")


if __name__ == "__main__":
    main()
