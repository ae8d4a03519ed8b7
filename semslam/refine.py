"""The edge snap: the checked mask's outline moved onto the depth edges of the frame.

The motion detectors and the guard decide at a fraction of the input size (``lk_vibe_rgbd``
and the guard's segments at a quarter of the pixels or fewer), and a segmenter's masks are
upsampled from its prototypes, so the mask that reaches full size has a blocky outline a few
pixels off the mover's: background pixels inside it, the mover's rim outside. A mover's
outline is a depth edge, and the frame's depth is at full size. The snap looks only at a band
of ``band_px`` pixels on either side of the outline. Each pixel there is compared with the
depth of the mask's sure interior (``band_px`` inside the outline) and of its sure exterior
(``band_px`` outside), both averaged over a window of ``window_px`` around it, and joins the
side whose depth it is closer to. It decides only where those two depths differ by more than
``min_gap_m`` and ``min_gap_rel`` of the depth (a mover standing on the floor meets it at the
floor's depth: there the outline stays as it was), and only on pixels with valid depth.

The snap moves the outline by at most ``band_px``: it neither adds a mover nor takes one
away. It runs on the checked mask (after the guard and its look-ahead), not on a detector's
own masks and not on an exact (ground-truth) mask. The snapped mask is the one the run
reports (``FrameResult.fused_mask``, the mask scores, the recording, ``save_masks``); the
odometry and the map still reject the checked mask grown by ``fusion.dilate_px``, and the
pixels the snap added: a margin around a mover costs them little, and a mask can only add to
what they reject.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from semslam.config import RefineOptions

__all__ = ["Snap", "snap_to_depth"]


@dataclass
class Snap:
    mask: np.ndarray  # H x W bool, the snapped mask
    added: np.ndarray | None  # H x W bool, the pixels the snap added (None when nothing changed)
    removed: np.ndarray | None  # H x W bool, the pixels it took out


def _box_sum(img: np.ndarray, k: int) -> np.ndarray:
    return cv2.boxFilter(img, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)


def snap_to_depth(mask: np.ndarray, depth: np.ndarray | None, opt: RefineOptions) -> Snap:
    """``mask`` (H x W bool) with its outline snapped onto the depth edges of ``depth`` (H x W
    metres, 0 where invalid); see the module's docstring."""
    if depth is None or opt.band_px == 0 or not mask.any():
        return Snap(mask, None, None)
    if depth.shape != mask.shape:
        raise ValueError(f"edge snap: depth of shape {depth.shape} for a mask of shape {mask.shape}")
    r, w = opt.band_px, opt.window_px
    h, wd = mask.shape
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    pad = 2 * r + w + 1
    y0, y1 = max(rows[0] - pad, 0), min(rows[-1] + pad + 1, h)
    x0, x1 = max(cols[0] - pad, 0), min(cols[-1] + pad + 1, wd)
    m = mask[y0:y1, x0:x1]
    z = np.asarray(depth[y0:y1, x0:x1], dtype=np.float32)
    valid = np.isfinite(z) & (z > 0)
    z = np.where(valid, z, np.float32(0))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))  # as the pipeline grows a mask: the band lies inside the mask grown by r
    mu = m.astype(np.uint8)
    inner = cv2.erode(mu, k, borderType=cv2.BORDER_REPLICATE) > 0
    outer = cv2.dilate(mu, k, borderType=cv2.BORDER_REPLICATE) == 0
    band = ~inner & ~outer & valid
    xy = cv2.findNonZero(band.view(np.uint8))  # (x, y) in row-major order, as np.nonzero gives them, in a fraction of its time
    if xy is None:
        return Snap(mask, None, None)
    xy = xy.reshape(-1, 2)
    bx, by = xy[:, 0], xy[:, 1]
    # the window's sums at half size (the window spans 2 (band_px + window_px) + 1 pixels),
    # read back at the band's pixels only
    vin = (inner & valid).astype(np.float32)
    vout = (outer & valid).astype(np.float32)
    planes = cv2.merge([vin, z * vin, vout, z * vout])  # H x W x 4, as np.dstack stacks them
    hh, hw = (planes.shape[0] + 1) // 2, (planes.shape[1] + 1) // 2
    half = cv2.resize(planes, (hw, hh), interpolation=cv2.INTER_AREA)
    sums = _box_sum(half, r + w + 1).reshape(-1, 4).take((by >> 1) * hw + (bx >> 1), axis=0)  # [by // 2, bx // 2] as one flat index
    n_in, n_out = sums[:, 0], sums[:, 2]
    z_in = sums[:, 1] / np.maximum(n_in, 1e-6)
    z_out = sums[:, 3] / np.maximum(n_out, 1e-6)
    zb = z[by, bx]
    decide = (n_in > 0.5 / 4) & (n_out > 0.5 / 4) & (np.abs(z_in - z_out) > np.maximum(opt.min_gap_m, opt.min_gap_rel * np.minimum(z_in, z_out)))
    inside = np.abs(zb - z_in) < np.abs(zb - z_out)
    new = m.copy()
    new[by[decide], bx[decide]] = inside[decide]
    if np.array_equal(new, m):
        return Snap(mask, None, None)
    out = mask.copy()
    out[y0:y1, x0:x1] = new
    added = np.zeros_like(mask)
    removed = np.zeros_like(mask)
    added[y0:y1, x0:x1] = new & ~m
    removed[y0:y1, x0:x1] = m & ~new
    return Snap(out, added, removed)
