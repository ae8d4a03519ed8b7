"""The default mask fuser: the union of every detector's mask, with motion confirmation of
uncertain regions.

A detector may mark some of its pixels as *candidates* (:attr:`DynamicMask.candidates`:
the ``yolact`` detector's people scoring below ``confirm_below``). With other detectors in
the run, each connected candidate region joins the fused mask only when at least
``fusion.confirm_overlap`` of it lies in another detector's mask (motion evidence); the
detector's other pixels join as they are. With one detector, its own verdict (``mask``) is
the fused mask.

The pipeline then grows the fused mask by ``fusion.dilate_px`` for rejection;
metrics and saved masks use the fused mask as the fuser returns it.
"""

from __future__ import annotations

import cv2
import numpy as np

from semslam import hookimpl


def fuse(masks, shape: tuple[int, int], confirm_overlap: float) -> np.ndarray:
    """The union of ``masks`` (:class:`DynamicMask`), candidate regions confirmed by the others'."""
    fused = np.zeros(shape, bool)
    if len(masks) <= 1 or not any(m.candidates is not None for m in masks):
        for m in masks:
            fused |= m.mask
        return fused
    for k, m in enumerate(masks):
        if m.candidates is None:
            fused |= m.mask
            continue
        fused |= m.mask & ~m.candidates
        if not m.candidates.any():
            continue
        others = np.zeros(shape, bool)
        for j, o in enumerate(masks):
            if j != k:
                others |= o.mask & ~o.candidates if o.candidates is not None else o.mask
        n, labels, stats, _ = cv2.connectedComponentsWithStats(m.candidates.view(np.uint8), connectivity=8, ltype=cv2.CV_32S)
        hits = np.bincount(labels[others & m.candidates], minlength=n)
        keep = hits >= confirm_overlap * stats[:, cv2.CC_STAT_AREA]
        keep[0] = False
        fused |= keep[labels]
    return fused


@hookimpl(trylast=True)
def semslam_fuse_masks(frame, masks, ctx):
    overlap = ctx.run.config.fusion.confirm_overlap if getattr(ctx, "run", None) is not None else 0.2
    return fuse(masks, frame.shape, overlap)
