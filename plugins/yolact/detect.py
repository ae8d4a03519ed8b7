"""Inference: image preprocessing, decoding, Fast NMS and mask assembly."""

from __future__ import annotations

import copy
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from semslam_plugins.yolact.box_utils import _sanitize, crop, decode, fast_nms
from semslam_plugins.yolact.config import PIXEL_MEAN_RGB, PIXEL_STD_RGB
from semslam_plugins.yolact.model import Yolact, inference_network


@dataclass
class Detections:
    """Detections for one image, in image pixels."""

    boxes: np.ndarray  # K x 4 x0, y0, x1, y1 in pixels: int64 as the official output (float32 with DetectOptions.float_boxes)
    classes: np.ndarray  # K int64, 0-based (no background)
    scores: np.ndarray  # K float32
    masks: np.ndarray  # K x H x W bool

    def __len__(self) -> int:
        return len(self.scores)


#: how an image becomes the network's input: ``official`` is the official ``FastBaseTransform``
#: (the float image resized bilinearly to the square input, then normalised); ``cv2`` resizes the
#: 8-bit image with OpenCV (``INTER_AREA`` when shrinking) before normalising
PREPROCESSING = ("official", "cv2")


def preprocess(rgb: np.ndarray, size: int, mode: str = "official") -> torch.Tensor:
    """RGB ``H x W x 3`` uint8 -> normalised ``3 x size x size`` float tensor (no aspect keeping).

    ``official`` matches the official ``FastBaseTransform`` to the float: the pixels as float32,
    ``torch.nn.functional.interpolate(..., mode="bilinear", align_corners=False)`` to the square
    input, minus the mean, over the standard deviation (its BGR constants in RGB order, the
    channel order it feeds the network). ``cv2`` is the OpenCV resize of the 8-bit image.
    """
    if mode == "official":
        x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).unsqueeze(0).float()
        x = F.interpolate(x, (size, size), mode="bilinear", align_corners=False)[0]
        mean = torch.tensor(PIXEL_MEAN_RGB, dtype=torch.float32).view(3, 1, 1)
        std = torch.tensor(PIXEL_STD_RGB, dtype=torch.float32).view(3, 1, 1)
        return (x - mean) / std
    if mode != "cv2":
        raise ValueError(f"preprocessing {mode!r}: expected one of {', '.join(PREPROCESSING)}")
    h, w = rgb.shape[:2]
    interp = cv2.INTER_AREA if size < min(h, w) else cv2.INTER_LINEAR  # anti-aliased when shrinking
    img = cv2.resize(rgb, (size, size), interpolation=interp).astype(np.float32)
    img = (img - np.asarray(PIXEL_MEAN_RGB, np.float32)) / np.asarray(PIXEL_STD_RGB, np.float32)
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))


def model_preprocessing(model: Yolact, given: str | None = None) -> str:
    """``given`` when set, else the preprocessing the model's weights file names
    (``meta["preprocess"]``: the one it was trained with), else ``official``."""
    mode = given or str(dict(getattr(model, "meta", {}) or {}).get("preprocess", "official"))
    if mode not in PREPROCESSING:
        raise ValueError(f"preprocessing {mode!r}: expected one of {', '.join(PREPROCESSING)}")
    return mode


@dataclass
class DetectOptions:
    conf_threshold: float = 0.05  # candidates whose best class score is below are dropped before NMS
    nms_threshold: float = 0.5  # Fast NMS IoU
    top_k_per_class: int = 200  # candidates per class entering Fast NMS
    max_detections: int = 100  # kept overall after NMS
    score_threshold: float = 0.0  # final filter (applied after NMS, before masks are assembled)
    top_k: int = 100  # final number of detections at most
    mask_threshold: float = 0.5  # binarise sigmoid(mask) above this (official value; see model_mask_threshold)
    float_boxes: bool = False  # boxes as float pixels instead of the official integers (truncated)
    preprocess: str | None = None  # "official" or "cv2"; None: the model's own (see model_preprocessing)
    fast: bool = True  # a copy of the network with batch norms folded, channels-last (model.inference_network), masks upsampled inside their boxes only (the same detections up to float rounding); False: the official arithmetic bit for bit
    precision: str = "fp32"  # the network's arithmetic, one of PRECISIONS (resolve_precision turns "auto" into one for a device)


#: the network's arithmetic: ``fp32`` the weights' own dtype; ``bf16`` the network in bfloat16
#: (the postprocess stays float32); ``fp16`` CUDA autocast to float16
PRECISIONS = ("fp32", "bf16", "fp16")


def native_bf16_cpu() -> bool:
    """Whether this CPU does bfloat16 arithmetic in hardware (AVX512-BF16 or AMX tiles).

    There oneDNN runs the network's bfloat16 convolutions about twice as fast as float32 ones;
    elsewhere it emulates them, slower than float32.
    """
    probes = (getattr(torch.cpu, "_is_avx512_bf16_supported", None), getattr(torch.cpu, "_is_amx_tile_supported", None))
    return any(bool(f()) for f in probes if f is not None)


def resolve_precision(precision: str, device: torch.device | str) -> str:
    """The arithmetic to run on ``device``: ``precision`` itself, or for ``auto`` fp16 on CUDA,
    bf16 on a CPU with native bfloat16 (:func:`native_bf16_cpu`), fp32 on any other CPU."""
    kind = torch.device(device).type
    if precision == "auto":
        if kind == "cuda":
            return "fp16"
        return "bf16" if kind == "cpu" and native_bf16_cpu() else "fp32"
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r}: expected auto or one of {', '.join(PRECISIONS)}")
    if precision == "fp16" and kind != "cuda":
        raise ValueError(f"precision fp16 runs on CUDA only (device {kind}); on a CPU use bf16 or fp32")
    return precision


def model_mask_threshold(model: Yolact, given: float | None = None) -> float:
    """``given`` when set, else the mask threshold the model's weights file recommends
    (``meta["mask_threshold"]``), else the official 0.5.

    A threshold chosen on validation data travels with the model it was chosen for.
    """
    if given is not None:
        return float(given)
    return float(dict(getattr(model, "meta", {}) or {}).get("mask_threshold", 0.5))


def detect_one(out: dict[str, torch.Tensor], b: int, opts: DetectOptions):
    """Decode + Fast NMS for batch item ``b`` of a network output (eval mode).

    :return: relative point-form boxes, classes (0-based), scores, coefficients.
    """
    boxes = decode(out["loc"][b], out["priors"])
    scores = out["conf"][b, :, 1:].t()  # C-1 x N
    best, _ = scores.max(dim=0)
    keep = best > opts.conf_threshold
    device = boxes.device
    if not bool(keep.any()):
        empty = torch.zeros(0, device=device)
        return empty.view(0, 4), empty.long(), empty, out["mask"].new_zeros(0, out["mask"].shape[-1])
    b_boxes, b_coef, cls, sc = fast_nms(boxes[keep], out["mask"][b, keep], scores[:, keep], opts.nms_threshold, opts.top_k_per_class, opts.max_detections)
    sel = sc > opts.score_threshold
    b_boxes, b_coef, cls, sc = b_boxes[sel], b_coef[sel], cls[sel], sc[sel]
    n = min(opts.top_k, len(sc))
    return b_boxes[:n], cls[:n], sc[:n], b_coef[:n]


def assemble_masks(proto: torch.Tensor, coeffs: torch.Tensor, boxes: torch.Tensor, height: int, width: int, threshold: float = 0.5, windowed: bool = False) -> torch.Tensor:
    """``sigmoid(proto @ coeffs^T)`` cropped to the boxes, upsampled to ``height x width``, above ``threshold``.

    ``windowed``: each mask is upsampled only over the output pixels whose bilinear taps reach
    its (padded) box, with the taps of ``F.interpolate(..., align_corners=False)``; every other
    pixel interpolates zeros and is off either way. The same masks up to float rounding, at a
    fraction of the cost (an instance covers a part of the frame; the full upsampling writes
    ``K x height x width`` floats).
    """
    if len(coeffs) == 0:
        return torch.zeros(0, height, width, dtype=torch.bool, device=proto.device)
    masks = torch.sigmoid(proto @ coeffs.t())  # h x w x K
    if windowed:
        return _assemble_windowed(masks, boxes, height, width, threshold)
    masks = crop(masks, boxes).permute(2, 0, 1).unsqueeze(0)
    masks = F.interpolate(masks, size=(height, width), mode="bilinear", align_corners=False)[0]
    return masks > threshold


def _bilinear_taps(n_in: int, n_out: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """For each of ``n_out`` output positions: the two input indices and their weights, as
    ``F.interpolate(mode="bilinear", align_corners=False)`` computes them (source
    ``(d + 0.5) * n_in / n_out - 0.5``, clamped at 0; the second tap clamped to the last input)."""
    scale = torch.tensor(n_in / n_out, dtype=torch.float32, device=device)
    src = ((torch.arange(n_out, dtype=torch.float32, device=device) + 0.5) * scale - 0.5).clamp(min=0)
    i0 = src.long().clamp(max=n_in - 1)
    i1 = (i0 + 1).clamp(max=n_in - 1)
    w1 = src - i0.float()
    return i0, i1, 1 - w1, w1


def _assemble_windowed(masks: torch.Tensor, boxes: torch.Tensor, height: int, width: int, threshold: float) -> torch.Tensor:
    """:func:`assemble_masks` with ``windowed``: ``masks`` is ``h x w x K`` after the sigmoid."""
    h, w, k = masks.shape
    dev = masks.device
    y0, y1, ywa, ywb = _bilinear_taps(h, height, dev)
    x0, x1, xwa, xwb = _bilinear_taps(w, width, dev)
    bx1, bx2 = _sanitize(boxes[:, 0], boxes[:, 2], w, 1)  # crop's padded box, in proto pixels
    by1, by2 = _sanitize(boxes[:, 1], boxes[:, 3], h, 1)
    cols = torch.arange(w, device=dev, dtype=boxes.dtype)
    rows = torch.arange(h, device=dev, dtype=boxes.dtype)
    col_in = (cols[None, :] >= bx1[:, None]) & (cols[None, :] < bx2[:, None])  # K x w
    row_in = (rows[None, :] >= by1[:, None]) & (rows[None, :] < by2[:, None])  # K x h
    out = torch.zeros(k, height, width, dtype=torch.bool, device=dev)
    col_need = (col_in[:, x0] | col_in[:, x1]).cpu().numpy()  # K x width: a tap inside the box
    row_need = (row_in[:, y0] | row_in[:, y1]).cpu().numpy()
    for i in range(k):
        cs, rs = np.flatnonzero(col_need[i]), np.flatnonzero(row_need[i])
        if not len(cs) or not len(rs):
            continue
        c, r = slice(int(cs[0]), int(cs[-1]) + 1), slice(int(rs[0]), int(rs[-1]) + 1)
        m = masks[:, :, i] * (row_in[i][:, None] & col_in[i][None, :]).to(masks.dtype)  # crop
        top, bottom = m[y0[r]], m[y1[r]]  # rows of the two vertical taps, n_rows x w
        xa, xb = x0[c], x1[c]
        val = ywa[r, None] * (xwa[c] * top[:, xa] + xwb[c] * top[:, xb]) + ywb[r, None] * (xwa[c] * bottom[:, xa] + xwb[c] * bottom[:, xb])
        out[i, r, c] = val > threshold
    return out


def postprocess(out: dict[str, torch.Tensor], b: int, height: int, width: int, opts: DetectOptions) -> Detections:
    """Full detections for batch item ``b``: boxes in pixels, full-resolution boolean masks."""
    boxes, cls, sc, coef = detect_one(out, b, opts)
    masks = assemble_masks(out["proto"][b], coef, boxes, height, width, opts.mask_threshold, windowed=opts.fast)
    scale = torch.tensor([width, height, width, height], dtype=boxes.dtype, device=boxes.device)
    px = (boxes * scale).clamp(min=0)
    px[:, 0::2] = px[:, 0::2].clamp(max=width)
    px[:, 1::2] = px[:, 1::2].clamp(max=height)
    px = px.float() if opts.float_boxes else px.long()  # the official postprocess truncates to integers
    return Detections(
        boxes=px.cpu().numpy().reshape(-1, 4),
        classes=cls.cpu().numpy().astype(np.int64),
        scores=sc.float().cpu().numpy(),
        masks=masks.cpu().numpy(),
    )


class Predictor:
    """Runs a :class:`Yolact` on RGB images, on its device, in the dtype of its weights.

    With ``opts.fast`` (the default) the network run is :func:`inference_network`'s copy of the
    model (batch norms folded, channels-last: about a fifth less time on a CPU, the same
    detections up to float rounding); ``model`` is left as it is. ``opts.precision`` ``bf16``
    runs a bfloat16 copy of that network (half the time on a CPU with native bfloat16, the
    person mask AP50 of the shipped model within 0.002 of float32 on its validation split),
    ``fp16`` the network under CUDA autocast; the postprocess is float32 either way.
    """

    def __init__(self, model: Yolact, opts: DetectOptions | None = None) -> None:
        self.model = model.eval()
        self.opts = opts or DetectOptions()
        first = next(model.parameters())
        self.device, self.dtype = first.device, first.dtype
        self.precision = resolve_precision(self.opts.precision, self.device)
        if self.precision == "bf16":
            self.dtype = torch.bfloat16
        self.net = inference_network(model, self.dtype) if self.opts.fast else (self.model if self.dtype == first.dtype else copy.deepcopy(model).to(self.dtype))
        self.memory_format = torch.channels_last if self.opts.fast else torch.contiguous_format
        self.size = model.arch.input_size
        self.preprocessing = model_preprocessing(model, self.opts.preprocess)

    def _forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        x = x.to(self.device, self.dtype).contiguous(memory_format=self.memory_format)
        if self.precision == "fp16":
            with torch.autocast(self.device.type, dtype=torch.float16):
                out = self.net(x)
        else:
            out = self.net(x)
        return {k: v.float() for k, v in out.items()}

    @torch.no_grad()
    def __call__(self, rgb: np.ndarray) -> Detections:
        h, w = rgb.shape[:2]
        out = self._forward(preprocess(rgb, self.size, self.preprocessing).unsqueeze(0))
        return postprocess(out, 0, h, w, self.opts)

    @torch.no_grad()
    def batch(self, images: list[np.ndarray]) -> list[Detections]:
        if not images:
            return []
        out = self._forward(torch.stack([preprocess(im, self.size, self.preprocessing) for im in images]))
        return [postprocess(out, i, im.shape[0], im.shape[1], self.opts) for i, im in enumerate(images)]
