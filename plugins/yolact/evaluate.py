"""Evaluation: COCO mask and box AP (pycocotools), per class, and a precision-recall curve.

The curve follows the paper's Figure 7: for a sweep of confidence thresholds,
detections scoring above the threshold are matched greedily (best score
first) to same-class ground truth at mask IoU >= 0.5; precision = TP / (TP +
FP), recall = TP / (TP + FN).
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from semslam import EvaluationError
from semslam_plugins.yolact.data import CocoIndex, load_image
from semslam_plugins.yolact.detect import Detections, DetectOptions, Predictor, model_mask_threshold, resolve_precision
from semslam_plugins.yolact.model import Yolact

log = logging.getLogger(__name__)

THRESHOLDS = tuple(np.round(np.arange(0.05, 1.0, 0.05), 2).tolist())
#: score thresholds of the pixel F1 (0.15: the detector's ``score_threshold``, 0.4: its ``moving_min_score``)
F1_THRESHOLDS = (0.15, 0.3, 0.4, 0.5)


@dataclass
class _Image:
    image_id: int
    gt: list[tuple[int, dict]]  # (category id, rle)
    det: list[tuple[int, float, dict]]  # (category id, score, rle)


def _rle(mask: np.ndarray) -> dict:
    r = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    r["counts"] = r["counts"].decode("ascii")
    return r


def _run(model: Yolact, index: CocoIndex, indices: list[int], opts: DetectOptions, progress: Callable[[int, int], None] | None):
    pred = Predictor(model, opts)
    name_to_cat = dict(zip(index.class_names, index.cat_ids))
    model_to_cat = {i: name_to_cat.get(n) for i, n in enumerate(model.arch.class_names)}
    results, per_image = [], []
    for n, i in enumerate(indices):
        rec = index.records[i]
        rgb = load_image(rec.file)
        det: Detections = pred(rgb)
        dets = []
        for k in range(len(det)):
            cat = model_to_cat.get(int(det.classes[k]))
            if cat is None:
                continue
            rle = _rle(det.masks[k])
            x0, y0, x1, y1 = (float(v) for v in det.boxes[k])
            score = float(det.scores[k])
            results.append({"image_id": rec.image_id, "category_id": cat, "score": score, "segmentation": rle, "bbox": [x0, y0, x1 - x0, y1 - y0]})
            dets.append((cat, score, rle))
        gts = []
        for a in rec.anns:
            seg = a["segmentation"]
            if isinstance(seg, list):
                rle = mask_utils.merge(mask_utils.frPyObjects(seg, rec.height, rec.width))
            elif isinstance(seg.get("counts"), list):
                rle = mask_utils.frPyObjects(seg, rec.height, rec.width)
            else:
                rle = seg
            gts.append((a["category_id"], rle))
        per_image.append(_Image(rec.image_id, gts, dets))
        if progress:
            progress(n + 1, len(indices))
    return results, per_image


def _cocoeval(gt: COCO, results: list[dict], iou_type: str, cat_ids: list[int], names: list[str]) -> dict[str, Any]:
    if not results:
        # no detections at all: every AP is 0, the instances are still counted (the CLI's table lists them)
        return {"AP": 0.0, "AP50": 0.0, "AP75": 0.0, "per_class": {n: {"AP": 0.0, "AP50": 0.0, "instances": len(gt.getAnnIds(catIds=[c]))} for c, n in zip(cat_ids, names)}}
    with contextlib.redirect_stdout(io.StringIO()):
        dt = gt.loadRes(results)
        ev = COCOeval(gt, dt, iou_type)
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    prec = ev.eval["precision"]  # T x R x K x A x M
    per_class = {}
    for k, (cid, name) in enumerate(zip(cat_ids, names)):
        p_all = prec[:, :, k, 0, -1]
        p50 = prec[0, :, k, 0, -1]
        has_gt = len(gt.getAnnIds(catIds=[cid])) > 0
        per_class[name] = {
            "AP": float(p_all[p_all > -1].mean()) if has_gt and (p_all > -1).any() else None,
            "AP50": float(p50[p50 > -1].mean()) if has_gt and (p50 > -1).any() else None,
            "instances": len(gt.getAnnIds(catIds=[cid])),
        }
    s = ev.stats
    return {"AP": float(s[0]), "AP50": float(s[1]), "AP75": float(s[2]), "AP_small": float(s[3]), "AP_medium": float(s[4]), "AP_large": float(s[5]), "AR100": float(s[8]), "per_class": per_class}


def pr_sweep(per_image: list[_Image], cat_ids: list[int], thresholds=THRESHOLDS, iou: float = 0.5) -> dict[str, list[dict[str, float]]]:
    """Precision and recall per confidence threshold, per category id and over all classes."""
    # per detection: (category, score, is_tp) with greedy matching at the lowest threshold, which is
    # threshold-independent for higher thresholds because matching goes best score first
    rows: dict[int, list[tuple[float, bool]]] = {c: [] for c in cat_ids}
    n_gt = {c: 0 for c in cat_ids}
    for im in per_image:
        for c in cat_ids:
            g = [r for cc, r in im.gt if cc == c]
            d = sorted([(s, r) for cc, s, r in im.det if cc == c], key=lambda x: -x[0])
            n_gt[c] += len(g)
            if not d:
                continue
            if not g:
                rows[c] += [(s, False) for s, _ in d]
                continue
            ious = mask_utils.iou([r for _, r in d], g, [0] * len(g))
            used = np.zeros(len(g), bool)
            for j, (s, _) in enumerate(d):
                cand = np.where(~used & (ious[j] >= iou))[0]
                if len(cand):
                    used[cand[np.argmax(ious[j, cand])]] = True
                    rows[c].append((s, True))
                else:
                    rows[c].append((s, False))
    out: dict[str, list[dict[str, float]]] = {}

    def curve(dets: list[tuple[float, bool]], total: int) -> list[dict[str, float]]:
        pts = []
        for t in thresholds:
            tp = sum(1 for s, ok in dets if s >= t and ok)
            fp = sum(1 for s, ok in dets if s >= t and not ok)
            pts.append({"threshold": float(t), "precision": tp / (tp + fp) if tp + fp else 1.0, "recall": tp / total if total else 0.0, "tp": tp, "fp": fp, "fn": total - tp})
        return pts

    for c in cat_ids:
        if n_gt[c]:
            out[str(c)] = curve(rows[c], n_gt[c])
    out["all"] = curve([x for c in cat_ids for x in rows[c]], sum(n_gt.values()))
    return out


def _union_area(rles: list[dict]) -> tuple[dict | None, int]:
    if not rles:
        return None, 0
    u = mask_utils.merge(rles) if len(rles) > 1 else rles[0]
    return u, int(mask_utils.area(u))


def pixel_f1(per_image: list[_Image], cat_ids: list[int], thresholds=F1_THRESHOLDS) -> dict[str, dict[str, dict[str, float]]]:
    """Pixel precision, recall and F1 of a class's mask (the union of its detections scoring at
    least the threshold) against the union of its ground truth, pixels summed over all images;
    per category id (with ground truth) and threshold."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for c in cat_ids:
        tp = {t: 0 for t in thresholds}
        fp = dict(tp)
        fn = dict(tp)
        any_gt = False
        for im in per_image:
            g, ga = _union_area([r for cc, r in im.gt if cc == c])
            any_gt |= ga > 0
            for t in thresholds:
                d, da = _union_area([r for cc, s, r in im.det if cc == c and s >= t])
                inter = int(mask_utils.area(mask_utils.merge([d, g], intersect=True))) if d is not None and g is not None else 0
                tp[t] += inter
                fp[t] += da - inter
                fn[t] += ga - inter
        if not any_gt:
            continue
        res = {}
        for t in thresholds:
            p = tp[t] / (tp[t] + fp[t]) if tp[t] + fp[t] else 1.0
            r = tp[t] / (tp[t] + fn[t]) if tp[t] + fn[t] else 0.0
            res[f"{t:g}"] = {"precision": p, "recall": r, "f1": 2 * p * r / (p + r) if p + r else 0.0}
        out[str(c)] = res
    return out


def plot_pr(curves: dict[str, list[dict[str, float]]], names: dict[str, str], path: Path, title: str = "YOLACT precision-recall") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5), dpi=120)
    for key, pts in curves.items():
        r = [p["recall"] for p in pts]
        pr = [p["precision"] for p in pts]
        label = names.get(key, key)
        style = dict(lw=2.5, color="black") if key == "all" else dict(lw=1.2)
        ax.plot(r, pr, marker="o", ms=3, label=label, **style)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(f"{title}\n(confidence thresholds {THRESHOLDS[0]}..{THRESHOLDS[-1]}, mask IoU >= 0.5)", fontsize=9)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def eval_options(model: Yolact, score_threshold: float = 0.0, mask_threshold: float | None = None, preprocess: str | None = None, precision: str = "fp32") -> DetectOptions:
    """Detection options for AP: candidates above 0.05, at most 50 per image, the model's own
    mask threshold and preprocessing unless ``mask_threshold`` / ``preprocess`` are given, the
    network in ``precision`` (``auto`` as the detector: :func:`~.detect.resolve_precision`)."""
    precision = resolve_precision(precision, next(model.parameters()).device)
    return DetectOptions(conf_threshold=0.05, score_threshold=score_threshold, top_k=50, mask_threshold=model_mask_threshold(model, mask_threshold), preprocess=preprocess, precision=precision)


def evaluate(
    model: Yolact,
    data_dir: str | Path,
    out_dir: str | Path | None = None,
    indices: list[int] | None = None,
    opts: DetectOptions | None = None,
    progress: Callable[[int, int], None] | None = None,
    f1_thresholds: tuple[float, ...] = F1_THRESHOLDS,
) -> dict[str, Any]:
    """Evaluate ``model`` on a COCO folder; with ``out_dir``, write ``metrics.json`` and ``pr_curve.png``.

    ``metrics["pixel_f1"][class][f"{t:g}"]`` is the class's pixel precision / recall / F1 at each
    score threshold of ``f1_thresholds`` (:func:`pixel_f1`)."""
    index = CocoIndex(data_dir)
    idx = list(range(len(index))) if indices is None else list(indices)
    if not idx:
        raise EvaluationError(f"{index.path}: no images to evaluate")
    opts = opts or eval_options(model)
    results, per_image = _run(model, index, idx, opts, progress)
    coco = dict(index.coco)
    keep = {index.records[i].image_id for i in idx}
    coco["images"] = [im for im in coco["images"] if im["id"] in keep]
    coco["annotations"] = [a for a in coco["annotations"] if a["image_id"] in keep]
    for a in coco["annotations"]:
        a.setdefault("iscrowd", 0)
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = coco
        gt.createIndex()
    cat_ids = index.cat_ids
    metrics = {
        "images": len(idx),
        "input_size": model.arch.input_size,
        "precision": opts.precision,
        "instances": len(coco["annotations"]),
        "detections": len(results),
        "mask": _cocoeval(gt, results, "segm", cat_ids, index.class_names),
        "box": _cocoeval(gt, results, "bbox", cat_ids, index.class_names),
    }
    curves = pr_sweep(per_image, cat_ids)
    names = {str(c): n for c, n in zip(cat_ids, index.class_names)} | {"all": "all classes"}
    metrics["pr_curve"] = {names[k]: v for k, v in curves.items()}
    metrics["pixel_f1"] = {names[k]: v for k, v in pixel_f1(per_image, cat_ids, f1_thresholds).items()}
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
        plot_pr(curves, names, out / "pr_curve.png")
        metrics["files"] = [str(out / "metrics.json"), str(out / "pr_curve.png")]
    return metrics
