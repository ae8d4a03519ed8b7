"""YOLACT instance segmentation as a semslam detector.

The detector segments every frame once (:func:`semslam_segment`) and marks the
instances of "absolutely moving" classes (people, animals) as dynamic
(:func:`semslam_detect_dynamic`), as the paper does: those scoring at least
``moving_min_score``, each without the pixels far from its median depth (a coarse mask's
spill onto the wall or floor behind). Beside other detectors, people scoring under
``confirm_below`` are *candidates* the fuser keeps only where another detector sees motion
in them, while it trusts that detector (:mod:`semslam_plugins.fusion`, which also judges the
other instances: a chair that moves is rejected whole). It loads the shipped
EfficientNet-Lite0 model (ImageNet trunk, trained on semslam's synthetic people over real
frames and synthetic rooms) by default, the faster small model
(``weights/yolact_small_synth_320.pt``, synthetic scenes only), any official
YOLACT checkpoint (``yolact_resnet50_54_800000.pth``, ``yolact_base_54_800000.pth``)
or a model trained with ``semslam yolact train``.

With ``worker`` (the default) each frame is segmented on a worker thread of its own as soon as
it is read (:func:`semslam_frame_read`, on the reader thread), so the network runs while the
main thread does the previous frame's detection, fusion, odometry and mapping (torch releases
the GIL in its convolutions); :func:`semslam_segment` waits for that frame's result. A frame
that was not handed over (read elsewhere, or out of order) is segmented on the spot. An error
on the worker is raised by :func:`semslam_segment` of its frame, naming it; the worker stops
with the run (:func:`semslam_run_end`, after a failed run too).

Class ids: a model trained on semslam's classes reports semslam's ids
(:mod:`semslam.classes`); a COCO model reports the semslam id where the class
exists in both tables (person, chair, tv, dog, couch -> sofa, ...) and
``100 + COCO index`` otherwise.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from semslam import BY_NAME, MOVING_CLASS_NAMES, DynamicMask, Instance, PluginError, class_color, hookimpl, validate_options

log = logging.getLogger(__name__)

__version__ = "0.1.0"

WEIGHTS_DIR = Path(__file__).parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "yolact_effnet_lite0_320.pt"  # EfficientNet-Lite0 at a 320 input, trained over real frames too; yolact_small_synth_320.pt: the small model, faster

#: COCO names that have a semslam counterpart under another name
COCO_TO_SEMSLAM = {"couch": "sofa", "potted plant": "plant", "dining table": "table", "tv": "tv"}

_PALETTE = [(255, 56, 56), (255, 157, 151), (255, 112, 31), (255, 178, 29), (207, 210, 49), (72, 249, 10), (146, 204, 23), (61, 219, 134), (26, 147, 52), (0, 212, 187), (44, 153, 168), (0, 194, 255), (52, 69, 147), (100, 115, 255), (0, 24, 236), (132, 56, 255), (82, 0, 133), (203, 56, 255), (255, 149, 200), (255, 55, 199)]  # fmt: skip


class YolactConfig(BaseModel):
    """Options of the ``yolact`` detector."""

    model_config = ConfigDict(extra="forbid")

    weights: Path | None = None  # weights file; default: the shipped EfficientNet-Lite0 model (DEFAULT_WEIGHTS)
    device: Literal["auto", "cpu", "cuda"] = "auto"  # auto = CUDA when available
    score_threshold: float = Field(0.15, ge=0.0, le=1.0)  # keep instances scoring at least this (YOLACT demo default)
    nms_threshold: float = Field(0.5, gt=0.0, le=1.0)  # Fast NMS IoU
    top_k: int = Field(30, ge=1)  # at most this many instances per frame
    moving_classes: list[str] = Field(default_factory=lambda: list(MOVING_CLASS_NAMES))  # rejected as dynamic
    dilate_px: int = Field(0, ge=0)  # grow the moving mask by this many pixels
    moving_min_score: float = Field(0.4, ge=0.0, le=1.0)  # moving-class instances scoring less stay in the semantic map but are not rejected
    confirm_below: float = Field(0.6, ge=0.0, le=1.0)  # beside other detectors, moving instances scoring less are rejected only where those confirm motion (0: off)
    depth_gate_m: float = Field(0.5, ge=0.0)  # a moving instance's pixels farther than this from its median depth are not rejected (0: off)
    depth_gate_rel: float = Field(0.2, ge=0.0)  # ... or farther than this fraction of the median depth, whichever is larger
    input_size: int | None = Field(None, ge=64)  # network input override (default: the model's)
    threads: int | None = Field(None, ge=1)  # torch CPU threads (process-wide; default: 1 with the worker on a CPU, which leaves the other cores to the rest of the frame; torch's choice without it)
    mask_threshold: float | None = Field(None, gt=0.0, lt=1.0)  # binarise masks above this (default: the weights file's, else 0.5)
    precision: Literal["auto", "fp32", "bf16", "fp16"] = "auto"  # network arithmetic; auto: fp16 on CUDA, bf16 on a CPU with AVX512-BF16 / AMX, else (and with fast false) fp32
    fast: bool = True  # batch norms folded, channels-last, masks upsampled inside their boxes (the same detections up to float rounding; false: the official arithmetic bit for bit)
    worker: bool = True  # segment each frame on a worker thread as it is read, overlapping the other stages (false: in semslam_segment)
    worker_ahead: int = Field(8, ge=1)  # at most this many frames handed to the worker and not yet taken; later ones are segmented on the spot


class YolactDetector:
    """YOLACT instance segmentation; instances of moving classes (person, dog, ...) are dynamic."""

    name = "yolact"
    Config = YolactConfig

    def __init__(self, options: dict) -> None:
        import torch

        from semslam_plugins.yolact.detect import DetectOptions, Predictor, model_mask_threshold, resolve_precision
        from semslam_plugins.yolact.train import pick_device
        from semslam_plugins.yolact.weights import load_weights

        self.cfg: YolactConfig = validate_options(self.Config, options, self.name)
        self.device = pick_device(self.cfg.device)
        threads = self.cfg.threads or (1 if self.cfg.worker and self.device.type == "cpu" else None)
        if threads:
            torch.set_num_threads(threads)
        self.weights = Path(self.cfg.weights) if self.cfg.weights else DEFAULT_WEIGHTS
        try:
            precision = "fp32" if self.cfg.precision == "auto" and not self.cfg.fast else resolve_precision(self.cfg.precision, self.device)
        except ValueError as e:  # fp16 asked for on a CPU
            raise PluginError(f"yolact: {e}") from None
        self.model = load_weights(self.weights, self.device, self.cfg.input_size)
        opts = DetectOptions(
            conf_threshold=min(0.05, self.cfg.score_threshold),
            nms_threshold=self.cfg.nms_threshold,
            score_threshold=self.cfg.score_threshold,
            top_k=self.cfg.top_k,
            mask_threshold=model_mask_threshold(self.model, self.cfg.mask_threshold),
            fast=self.cfg.fast,
            precision=precision,
        )
        self.predictor = Predictor(self.model, opts)
        self.class_names = list(self.model.arch.class_names)
        self.class_ids = [self._semslam_id(i, n) for i, n in enumerate(self.class_names)]
        self.moving = {n.lower() for n in self.cfg.moving_classes}
        self._cache: tuple[int, int, list[Instance]] | None = None
        self._lock = threading.Lock()  # guards the worker and the frames handed to it
        self._model_lock = threading.Lock()  # one forward pass at a time (the worker's, or one on the spot)
        self._pool: ThreadPoolExecutor | None = None
        self._pending: dict[int, tuple[object, Future]] = {}  # frame index -> (frame, its future)
        self._closed = False  # after semslam_run_end: no frame is handed over any more
        self.compute_ms = 0.0  # the network's time over the frames segmented (worker or not)
        self.frames_segmented = 0
        log.info("yolact: %s on %s (%s, input %d), %d classes", self.weights, self.device, opts.precision, self.model.arch.input_size, len(self.class_names))

    @staticmethod
    def _semslam_id(index: int, name: str) -> int:
        sem = BY_NAME.get(COCO_TO_SEMSLAM.get(name, name))
        return sem.id if sem is not None else 100 + index

    def _color(self, cid: int, k: int) -> tuple[int, int, int]:
        return class_color(cid) if cid < 100 else _PALETTE[k % len(_PALETTE)]

    def instances(self, frame) -> list[Instance]:
        """Segment ``frame`` (cached per frame): the worker's result when the frame was handed to
        it (:func:`semslam_frame_read`), else on the spot."""
        key = (frame.index, id(frame))
        if self._cache is not None and self._cache[:2] == key:
            return self._cache[2]
        out = self._take(frame)
        if out is None:
            out = self._segment(frame)
        self._cache = (*key, out)
        return out

    def _segment(self, frame) -> list[Instance]:
        """Run the network on ``frame`` (on the calling thread)."""
        t = time.perf_counter()
        with self._model_lock:
            det = self.predictor(frame.rgb)
        out = []
        for k in range(len(det)):
            ci = int(det.classes[k])
            out.append(
                Instance(
                    class_id=self.class_ids[ci],
                    class_name=self.class_names[ci],
                    score=float(det.scores[k]),
                    mask=det.masks[k],
                    box=tuple(float(v) for v in det.boxes[k]),
                    source=self.name,
                )
            )
        self.compute_ms += (time.perf_counter() - t) * 1e3
        self.frames_segmented += 1
        return out

    # -- the worker ------------------------------------------------------------------------------

    def submit(self, frame) -> bool:
        """Hand ``frame`` to the worker thread (started on first use); False when it was not
        (``worker`` off, the run ended, or ``worker_ahead`` frames already wait)."""
        if not self.cfg.worker:
            return False
        with self._lock:
            if self._closed or len(self._pending) >= self.cfg.worker_ahead or frame.index in self._pending:
                return False
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="semslam-yolact")
            self._pending[frame.index] = (frame, self._pool.submit(self._segment, frame))
        return True

    def _take(self, frame) -> list[Instance] | None:
        """The worker's instances for ``frame`` (waiting for them), or None when it was not
        handed over. Frames handed over before it and never taken are dropped."""
        with self._lock:
            entry = self._pending.pop(frame.index, None)
            stale = [i for i in self._pending if i < frame.index]
            for i in stale:
                self._pending.pop(i)[1].cancel()  # not taken in order: segmented on the spot if asked for later
        if entry is None or entry[0] is not frame:
            return None  # another frame object with the same index: its own pixels are segmented
        try:
            return entry[1].result()
        except Exception as e:
            raise PluginError(f"yolact: segmenting frame {frame.stamp_name} (index {frame.index}) on the worker thread failed: {type(e).__name__}: {e}") from e

    def close(self) -> None:
        """Stop the worker: frames not yet segmented are dropped, the one in progress is waited for."""
        with self._lock:
            self._closed = True
            pool, self._pool = self._pool, None
            pending, self._pending = self._pending, {}
        for _, fut in pending.values():
            fut.cancel()
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    @hookimpl
    def semslam_run_start(self, run) -> None:
        with self._lock:
            self._closed = False
        self.compute_ms, self.frames_segmented = 0.0, 0

    @hookimpl
    def semslam_frame_read(self, frame) -> None:
        self.submit(frame)

    @hookimpl
    def semslam_run_end(self, run) -> None:
        self.close()

    @hookimpl
    def semslam_metrics(self, run) -> dict:
        n = self.frames_segmented
        return {
            "yolact": {
                "worker": self.cfg.worker,
                "precision": self.predictor.precision,
                "input_size": self.model.arch.input_size,
                "network_ms_per_frame": round(self.compute_ms / n, 2) if n else None,
                "frames_segmented": n,
            }
        }

    @hookimpl
    def semslam_segment(self, frame, ctx) -> list[Instance]:
        inst = self.instances(frame)
        if ctx is not None and getattr(ctx, "log", None) is not None and ctx.log.enabled:
            ids = np.zeros(frame.rgb.shape[:2], np.uint16)
            classes: dict[int, tuple[str, tuple[int, int, int]]] = {}
            for k in sorted(range(len(inst)), key=lambda k: inst[k].score):  # best score painted last
                ids[inst[k].mask] = k + 1
                classes[k + 1] = (inst[k].class_name, self._color(inst[k].class_id, k))
            ctx.log.segmentation("world/camera/image/instances", ids, classes)
            if inst:
                boxes = np.array([i.box for i in inst], np.float32)
                ctx.log.boxes2d(
                    "world/camera/image/instances/boxes",
                    boxes,
                    labels=[f"{i.class_name} {i.score:.2f}" for i in inst],
                    colors=[self._color(i.class_id, k) for k, i in enumerate(inst)],
                )
        return inst

    @hookimpl
    def semslam_detect_dynamic(self, frame, ctx) -> DynamicMask:
        inst = self.instances(frame)
        h, w = frame.rgb.shape[:2]
        mask = np.zeros((h, w), bool)
        sure = np.zeros((h, w), bool)  # instances scoring at least confirm_below
        unsure: list[np.ndarray] = []
        score = np.zeros((h, w), np.float32)
        grow = self._grower()
        for i in inst:
            if i.class_name.lower() not in self.moving:
                continue
            m = grow(self._depth_gate(frame.depth, i.mask))
            if i.score >= self.cfg.moving_min_score:
                mask |= m
                np.maximum(score, np.where(m, np.float32(i.score), np.float32(0)), out=score)
            if i.score >= self.cfg.confirm_below:
                sure |= m
            else:
                unsure.append(m)
        candidates = [c for c in (u & ~sure for u in unsure) if c.any()]
        return DynamicMask(self.name, mask, score, candidates=candidates)

    def _grower(self):
        """Grows a mask by ``dilate_px`` (identity when 0)."""
        if not self.cfg.dilate_px:
            return lambda a: a
        k = 2 * self.cfg.dilate_px + 1
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
        return lambda a: cv2.dilate(a.view(np.uint8), kernel).view(bool) if a.any() else a

    def _depth_gate(self, depth: np.ndarray | None, m: np.ndarray) -> np.ndarray:
        """The instance mask without the pixels far from its median depth: the background or
        floor a coarse mask spills onto (pixels without depth are kept)."""
        if depth is None or (self.cfg.depth_gate_m <= 0 and self.cfg.depth_gate_rel <= 0):
            return m
        zm = depth[m]  # only the instance's pixels are judged
        z = zm[np.isfinite(zm) & (zm > 0)]
        if len(z) < 20:
            return m
        med = float(np.median(z))
        tol = max(self.cfg.depth_gate_m, self.cfg.depth_gate_rel * med)
        out = m.copy()
        out[m] = ~(zm > 0) | (np.abs(zm - med) <= tol)  # no reading (0, NaN) kept; +inf is far
        return out


@hookimpl
def semslam_register_detectors():
    return [YolactDetector]


@hookimpl
def semslam_register_commands(cli):
    from semslam_plugins.yolact.cli import app

    cli.add_typer(app, name="yolact", help="YOLACT instance segmentation: render data, train, evaluate.")
