"""YOLACT speed: ms/frame and fps of the shipped small model on 640x480 frames, and of ResNet-50 at 550.

Times the whole detector path (resize + normalise, network, decode, Fast NMS,
mask assembly at full resolution) on synthetic frames. ResNet-50 runs with
random weights (the official checkpoint is not shipped); its speed does not
depend on the weights. On CUDA (when present) ResNet-50 is also timed in fp16.

    python benchmarks/bench_yolact.py [--frames 30] [--threads N] [--skip-resnet] [--official]

The detector path is the default fast one (batch norms folded, channels-last, masks upsampled
inside their boxes: ``DetectOptions.fast``); ``--official`` times the official arithmetic
(``fast=False``) instead.

With ``--accuracy DIR`` (repeatable: COCO folders of ``semslam yolact render``, e.g. movers
composited into real frames that no model was trained on) it prints, for each set and each
model (``--weights`` and every ``--compare`` file), the person mask AP50 (COCOeval) and the
person mask F1: the pixels of the union of the person detections scoring at least
``--f1-score`` (default 0.4, the detector's ``moving_min_score``) against the union of the
ground-truth people, summed over the set. ``--target`` names the figure both must reach
(default 0.7). Timing is skipped unless ``--speed`` is given too.

    python benchmarks/bench_yolact.py --accuracy data/eval_7s100 --accuracy data/eval_7s400 \
        --weights plugins/yolact/weights/NEW.pt --compare plugins/yolact/weights/yolact_small_synth_320.pt --threads 1
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from semslam_plugins.yolact import DEFAULT_WEIGHTS
from semslam_plugins.yolact.config import resnet50
from semslam_plugins.yolact.detect import DetectOptions, Predictor
from semslam_plugins.yolact.model import Yolact, count_parameters
from semslam_plugins.yolact.weights import load_weights


def frames(n: int, w: int = 640, h: int = 480) -> list[np.ndarray]:
    try:
        from semslam.config import SyntheticOptions
        from semslam.sim import SyntheticSequence

        seq = SyntheticSequence(SyntheticOptions(seed=4242, frames=max(n, 2), width=w, height=h, people=2))
        return [seq.frame(i % len(seq)).rgb for i in range(min(n, 8))]
    except ImportError:
        rng = np.random.default_rng(0)
        return [rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for _ in range(4)]


def time_predictor(pred: Predictor, images: list[np.ndarray], n: int, warmup: int = 3, sync=None) -> dict[str, float]:
    for i in range(warmup):
        pred(images[i % len(images)])
    times = []
    dets = 0
    for i in range(n):
        t0 = time.perf_counter()
        d = pred(images[i % len(images)])
        if sync:
            sync()
        times.append(time.perf_counter() - t0)
        dets += len(d)
    ms = 1000 * float(np.median(times))
    return {"ms_per_frame_median": round(ms, 2), "ms_per_frame_mean": round(1000 * float(np.mean(times)), 2), "fps": round(1000 / ms, 1), "frames": n, "detections_per_frame": round(dets / n, 1)}


def accuracy(weights: list[str], sets: list[str], f1_score: float = 0.4, target: float = 0.7) -> dict:
    """Person mask AP50 and pixel F1 of each weights file on each COCO folder; prints a table."""
    from semslam_plugins.yolact.evaluate import F1_THRESHOLDS, eval_options, evaluate

    out: dict = {}
    print(f"{'set':<28} {'model':<36} {'people':>6} {'mask AP50':>9} {'mask F1':>8}  target {target:g}")
    for w in weights:
        model = load_weights(w)
        name = Path(w).name
        for d in sets:
            m = evaluate(model, d, opts=eval_options(model), f1_thresholds=tuple(sorted({*F1_THRESHOLDS, f1_score})))
            person = m["mask"]["per_class"].get("person") or {}
            ap50 = person.get("AP50")
            f1s = m["pixel_f1"].get("person", {})
            key = f"{f1_score:g}"
            f1 = f1s.get(key, {}).get("f1")
            ok = ap50 is not None and f1 is not None and ap50 >= target and f1 >= target
            row = {"people": person.get("instances", 0), "person_mask_AP50": ap50, "person_mask_F1": f1, "f1_score_threshold": f1_score, "pixel_f1": f1s, "meets_target": ok}
            out.setdefault(Path(d).name, {})[name] = row
            fa = "-" if ap50 is None else f"{ap50:.3f}"
            ff = "-" if f1 is None else f"{f1:.3f}"
            print(f"{Path(d).name:<28} {name:<36} {row['people']:>6} {fa:>9} {ff:>8}  {'yes' if ok else 'no'}", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--skip-resnet", action="store_true")
    ap.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    ap.add_argument("--accuracy", action="append", default=[], metavar="DIR", help="a COCO folder to measure person mask AP50 / F1 on (repeatable)")
    ap.add_argument("--compare", action="append", default=[], metavar="WEIGHTS", help="with --accuracy: another weights file to measure (repeatable)")
    ap.add_argument("--f1-score", type=float, default=0.4, help="with --accuracy: the score threshold of the person mask F1")
    ap.add_argument("--target", type=float, default=0.7, help="with --accuracy: the AP50 and F1 both must reach")
    ap.add_argument("--speed", action="store_true", help="with --accuracy: time the detectors too")
    ap.add_argument("--official", action="store_true", help="time the official arithmetic (DetectOptions.fast=False) instead of the fast path")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.accuracy:
        acc = accuracy([args.weights, *args.compare], args.accuracy, args.f1_score, args.target)
        if not args.speed:
            print(json.dumps({"accuracy": acc}, indent=2))
            return
    images = frames(args.frames)
    report: dict = {"torch": torch.__version__, "cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads(), "frame": "640x480", "fast": not args.official}

    small = load_weights(args.weights)
    opts = DetectOptions(score_threshold=0.15, top_k=30, fast=not args.official)  # the detector plugin's defaults
    report["small_cpu"] = {"input": small.arch.input_size, "params_M": round(count_parameters(small) / 1e6, 2), **time_predictor(Predictor(small, opts), images, args.frames)}
    print(f"small  @ {small.arch.input_size}  CPU : {report['small_cpu']['ms_per_frame_median']:7.1f} ms/frame  {report['small_cpu']['fps']:6.1f} fps")

    if not args.skip_resnet:
        torch.manual_seed(0)
        r50 = Yolact(resnet50()).eval()
        n_cpu = max(3, args.frames // 6)
        report["resnet50_cpu"] = {"input": 550, "params_M": round(count_parameters(r50) / 1e6, 2), **time_predictor(Predictor(r50, opts), images, n_cpu, warmup=1)}
        print(f"R50    @ 550  CPU : {report['resnet50_cpu']['ms_per_frame_median']:7.1f} ms/frame  {report['resnet50_cpu']['fps']:6.1f} fps")
        if torch.cuda.is_available():
            report["gpu"] = torch.cuda.get_device_name(0)
            for name, half in (("resnet50_cuda_fp32", False), ("resnet50_cuda_fp16", True)):
                m = Yolact(resnet50()).cuda().eval()
                if half:
                    m = m.half()
                p = Predictor(m, opts)  # runs in the weights' dtype
                report[name] = {"input": 550, **time_predictor(p, images, args.frames, warmup=5, sync=torch.cuda.synchronize)}
                print(f"R50    @ 550  {name[9:]:<9}: {report[name]['ms_per_frame_median']:7.1f} ms/frame  {report[name]['fps']:6.1f} fps")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
