"""YOLACT speed: ms/frame and fps of the shipped default model (or ``--weights``) on 640x480 frames, and of ResNet-50 at 550.

Times the whole detector path (resize + normalise, network, decode, Fast NMS,
mask assembly at full resolution) on synthetic frames. ResNet-50 runs with
random weights (the official checkpoint is not shipped); its speed does not
depend on the weights. On CUDA (when present) ResNet-50 is also timed in fp16.

    python benchmarks/bench_yolact.py [--frames 30] [--threads N] [--skip-resnet] [--official] [--input-size N ...] [--precision P ...]

The detector path is the default fast one (batch norms folded, channels-last, masks upsampled
inside their boxes: ``DetectOptions.fast``); ``--official`` times the official arithmetic
(``fast=False``) instead.

With ``--accuracy DIR`` (repeatable: COCO folders of ``semslam yolact render``, e.g. movers
composited into real frames that no model was trained on) it prints, for each set and each
model (``--weights`` and every ``--compare`` file), the person mask AP50 (COCOeval) and the
person mask F1: the pixels of the union of the person detections scoring at least
``--f1-score`` (default 0.4, the detector's ``moving_min_score``) against the union of the
ground-truth people, summed over the set. ``--target`` names the figure both must reach
(default 0.7). ``--input-size N`` (repeatable; also with ``--real``) runs every model at that square input
instead of its own (the detector's ``input_size`` option); ``--precision P`` (repeatable: auto, fp32,
bf16) runs the network in that arithmetic (the detector's ``precision`` option; default auto, as
the detector: bf16 on a CPU with native bfloat16, else fp32). Timing is skipped unless ``--speed``
is given too.

With ``--real DIR`` (a real TUM-layout sequence with ground-truth poses and no masks, e.g.
``bonn_crowd_830-909``) it prints per model the person detections per frame (score at least
``--f1-score``) and how many of them lie on static structure: at least 80 % of their pixels
hold depth that, moved with the ground-truth poses into the frames 10 before and after, meets
the depth seen there (a chair, a desk, or a person standing still); ``--sheet PNG`` draws four
frames per model.

    python benchmarks/bench_yolact.py --accuracy data/eval_7s100 --accuracy data/eval_7s400 \
        --weights plugins/yolact/weights/NEW.pt --compare plugins/yolact/weights/yolact_small_synth_320.pt --threads 1
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from semslam_plugins.yolact import DEFAULT_WEIGHTS
from semslam_plugins.yolact.config import resnet50
from semslam_plugins.yolact.detect import PRECISIONS, DetectOptions, Predictor, resolve_precision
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


def _models(weights: list[str], input_sizes: list[int] | None, precisions: list[str] | None = None):
    """Each weights file loaded at each of ``input_sizes`` (default: its own input) and run in each
    of ``precisions`` (default: auto): (name for the tables, the input and the arithmetic added
    when several are asked for, model, precision resolved for its device)."""
    for w in weights:
        for size in input_sizes or [None]:
            model = load_weights(w, input_size=size)
            for prec in precisions or ["auto"]:
                arith = resolve_precision(prec, next(model.parameters()).device)
                name = Path(w).name + (f" @ {model.arch.input_size}" if input_sizes else "") + (f" {arith}" if precisions and len(precisions) > 1 else "")
                yield name, model, arith


def accuracy(weights: list[str], sets: list[str], f1_score: float = 0.4, target: float = 0.7, input_sizes: list[int] | None = None, precisions: list[str] | None = None) -> dict:
    """Person mask AP50 and pixel F1 of each weights file on each COCO folder, at each of
    ``input_sizes`` (default: the file's own input); prints a table."""
    from semslam_plugins.yolact.evaluate import F1_THRESHOLDS, eval_options, evaluate

    out: dict = {}
    print(f"{'set':<28} {'model':<36} {'people':>6} {'mask AP50':>9} {'mask F1':>8}  target {target:g}")
    for name, model, arith in _models(weights, input_sizes, precisions):
        for d in sets:
            m = evaluate(model, d, opts=eval_options(model, precision=arith), f1_thresholds=tuple(sorted({*F1_THRESHOLDS, f1_score})))
            person = m["mask"]["per_class"].get("person") or {}
            ap50 = person.get("AP50")
            f1s = m["pixel_f1"].get("person", {})
            key = f"{f1_score:g}"
            f1 = f1s.get(key, {}).get("f1")
            ok = ap50 is not None and f1 is not None and ap50 >= target and f1 >= target
            row = {
                "input_size": model.arch.input_size,
                "precision": arith,
                "people": person.get("instances", 0),
                "person_mask_AP50": ap50,
                "person_mask_F1": f1,
                "f1_score_threshold": f1_score,
                "pixel_f1": f1s,
                "meets_target": ok,
            }
            out.setdefault(Path(d).name, {})[name] = row
            fa = "-" if ap50 is None else f"{ap50:.3f}"
            ff = "-" if f1 is None else f"{f1:.3f}"
            print(f"{Path(d).name:<28} {name:<36} {row['people']:>6} {fa:>9} {ff:>8}  {'yes' if ok else 'no'}", flush=True)
    return out


def static_pixels(frames: list, i: int, gap: int, abs_m: float = 0.04, rel: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Which pixels of frame ``i`` show static structure, judged with the ground-truth poses: its depth,
    moved into frames ``i - gap`` and ``i + gap``, is not seen through there (a neighbour's reading
    beyond ``z + abs_m + rel * z`` means what stood there left; a nearer one hides the place and says
    nothing). Returns ``static`` and ``known`` (depth in ``i`` and a neighbour that saw the place)."""
    from semslam.motion import seen_through

    f = frames[i]
    static = f.depth > 0
    known = np.zeros_like(static)
    for j in (i - gap, i + gap):
        if not 0 <= j < len(frames):
            continue
        g = frames[j]
        kn, moved = seen_through(f.depth, f.intrinsics, np.linalg.inv(g.gt_pose) @ f.gt_pose, g.depth, abs_m, rel, z_min=0.1)
        known |= kn
        static &= ~moved  # the neighbour sees through the place: what was there moved
    known &= f.depth > 0
    return static & known, known


def real_people(
    weights: list[str],
    folder: str,
    frames: int,
    gap: int = 10,
    min_score: float = 0.4,
    static_share: float = 0.8,
    sheet: str | None = None,
    input_sizes: list[int] | None = None,
    precisions: list[str] | None = None,
) -> dict:
    """Person detections on a real sequence with ground-truth poses and no masks (``bonn_crowd_830-909``):
    per frame, how many person detections score at least ``min_score``, and how many of those lie
    on static structure (at least ``static_share`` of their pixels with known depth pass
    :func:`static_pixels`: a chair, a desk; or a person standing still)."""
    import cv2

    from semslam.datasets.tum import TumSequence
    from semslam_plugins.yolact.evaluate import eval_options

    seq = TumSequence(folder)
    n = min(frames, len(seq))
    fr = [seq.frame(i) for i in range(n)]
    if any(f.gt_pose is None for f in fr):
        raise SystemExit(f"{folder}: every frame needs a ground-truth pose (groundtruth.txt)")
    stat = [static_pixels(fr, i, gap) for i in range(n)]
    out: dict = {}
    print(f"{'model':<36} {'frames':>6} {'people/frame':>12} {'on static/frame':>15} {'static share of person px':>26}")
    tiles = []
    for name, model, arith in _models(weights, input_sizes, precisions):
        o = eval_options(model, precision=arith)
        o.score_threshold = min_score
        pred = Predictor(model, o)
        person = model.arch.class_names.index("person")
        n_det = n_static = 0
        px_static = px_known = 0
        row_tiles = []
        for i, f in enumerate(fr):
            d = pred(f.rgb)
            st, kn = stat[i]
            img = cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR) if sheet and i % max(1, n // 4) == 0 and len(row_tiles) < 4 else None
            for k in np.nonzero(d.classes == person)[0]:
                m = d.masks[k]
                s_k, k_k = int((m & st).sum()), int((m & kn).sum())
                n_det += 1
                px_static += s_k
                px_known += k_k
                on_static = k_k > 0 and s_k >= static_share * k_k
                n_static += on_static
                if img is not None:
                    cnt, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
                    cv2.drawContours(img, cnt, -1, (0, 0, 255) if on_static else (0, 255, 0), 2)
                    x0, y0 = int(d.boxes[k][0]), int(d.boxes[k][1])
                    cv2.putText(img, f"{d.scores[k]:.2f}", (x0, max(12, y0 + 14)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
            if img is not None:
                row_tiles.append(cv2.resize(img, (320, 240)))
        tiles.append(np.hstack(row_tiles) if row_tiles else None)
        share = px_static / px_known if px_known else float("nan")
        out[name] = {"frames": n, "person_detections_per_frame": n_det / n, "on_static_per_frame": n_static / n, "static_share_of_person_pixels": share, "min_score": min_score}
        print(f"{name:<36} {n:>6} {n_det / n:>12.2f} {n_static / n:>15.2f} {share:>26.3f}", flush=True)
    if sheet and all(t is not None for t in tiles):
        cv2.imwrite(sheet, np.vstack(tiles))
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
    ap.add_argument("--input-size", action="append", type=int, default=[], metavar="N", help="with --accuracy or --real: run each model at this square input instead of its own (repeatable)")
    ap.add_argument("--precision", action="append", default=[], choices=["auto", *PRECISIONS], help="the network's arithmetic (repeatable; default auto, as the detector)")
    ap.add_argument("--speed", action="store_true", help="with --accuracy: time the detectors too")
    ap.add_argument("--official", action="store_true", help="time the official arithmetic (DetectOptions.fast=False) instead of the fast path")
    ap.add_argument("--real", metavar="DIR", help="a real TUM-layout sequence with ground-truth poses and no masks: person detections per frame, and how many lie on static structure")
    ap.add_argument("--real-frames", type=int, default=80, help="with --real: frames used")
    ap.add_argument("--sheet", metavar="PNG", help="with --real: a contact sheet of four frames per model (green: a person detection on moving structure, red: on static)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.real:
        print(
            json.dumps(
                {"real": real_people([args.weights, *args.compare], args.real, args.real_frames, min_score=args.f1_score, sheet=args.sheet, input_sizes=args.input_size, precisions=args.precision)},
                indent=2,
            )
        )
        return
    if args.accuracy:
        acc = accuracy([args.weights, *args.compare], args.accuracy, args.f1_score, args.target, args.input_size, args.precision)
        if not args.speed:
            print(json.dumps({"accuracy": acc}, indent=2))
            return
    images = frames(args.frames)
    report: dict = {"torch": torch.__version__, "cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads(), "frame": "640x480", "fast": not args.official}

    opts = DetectOptions(score_threshold=0.15, top_k=30, fast=not args.official)  # the detector plugin's defaults
    report["cpu"] = []
    for name, model, arith in _models([args.weights], args.input_size, args.precision):
        o = replace(opts, precision=arith)
        row = {"weights": name, "input": model.arch.input_size, "precision": arith, "params_M": round(count_parameters(model) / 1e6, 2), **time_predictor(Predictor(model, o), images, args.frames)}
        report["cpu"].append(row)
        print(f"{Path(args.weights).name} @ {row['input']} {arith} CPU : {row['ms_per_frame_median']:7.1f} ms/frame  {row['fps']:6.1f} fps")

    if not args.skip_resnet:
        torch.manual_seed(0)
        r50 = Yolact(resnet50()).eval()
        n_cpu = max(3, args.frames // 6)
        report["resnet50_cpu"] = []
        for prec in args.precision or ["auto"]:
            arith = resolve_precision(prec, "cpu")
            row = {"input": 550, "precision": arith, "params_M": round(count_parameters(r50) / 1e6, 2), **time_predictor(Predictor(r50, replace(opts, precision=arith)), images, n_cpu, warmup=1)}
            report["resnet50_cpu"].append(row)
            print(f"R50    @ 550 {arith} CPU : {row['ms_per_frame_median']:7.1f} ms/frame  {row['fps']:6.1f} fps")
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
