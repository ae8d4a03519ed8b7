"""The default mask fuser: a verdict per segmented instance, and the motion masks around them.

**Per instance** (``fusion.instances``, on by default) when the run has a segmenter (a detector
that implements ``semslam_segment``: ``yolact``, ``gt_labels``) and a motion detector beside it
(any other detector: ``lk_vibe``, ``depth_check``, ...):

* what the segmenter marks dynamic itself stays dynamic: for ``yolact`` its instances of
  "absolutely moving" classes (its ``moving_classes`` scoring ``moving_min_score``, without the
  pixels far from their median depth). Its *candidate* regions (``yolact``'s people under
  ``confirm_below``) stay only where ``fusion.confirm_overlap`` of them moves, while the motion
  masks are trusted (below), once the run has had ``fusion.verdict_frames`` frames (3: before,
  the motion detectors have nothing or too little to compare with, and the segmenter's verdict
  stands);
* every other instance of the segmenter scoring at least ``fusion.instance_min_score`` is judged
  whole: one of a moving class (``fusion.moving_classes``) is dynamic when the trusted motion
  masks cover ``fusion.confirm_overlap`` of it, one of any other class (a chair, a box) when they
  cover ``fusion.instance_overlap`` of it. A dynamic instance joins the fused mask whole (every
  pixel but those far from its median depth, ``fusion.depth_gate_m`` / ``depth_gate_rel``: a
  coarse mask's spill onto the wall behind); on a static one, the motion pixels are dropped
  (``fusion.instance_veto``) when they cover less than ``fusion.veto_cover`` (a tenth) of it:
  noise on a still chair goes, while the moving edges of a box the segmenter calls a box stay
  (too little of it moves to mask it whole, too much to be noise). A static verdict covers the
  instance's own surface only (its pixels within the depth gate) and does not overrule an
  overlapping instance whose motion pixels stay (a box sliding in front of a wall-sized bogus
  instance keeps its moving edges);
* motion pixels outside every judged instance pass through while the motion masks are trusted,
  and only within ``fusion.near_px`` of a dynamic region while they are not; but not those within
  ``fusion.trail_px`` of a dynamic instance that lie behind it (past its depth gate): the
  background the mover uncovers, where a motion detector fires though nothing there moves; and
  only the regions of them that touch the previous frame's (grown by ``fusion.persist_px``): a
  mover the segmenter does not know stays from frame to frame, a motion detector's speck of noise
  blinks on and off (the first frame's pass as they are; a new mover joins one frame late);
* and a region of that motion which touches a dynamic instance keeps its pixels farther than
  ``fusion.clip_px`` from it only on motion evidence of its own (the frame's mask-blind tracks,
  ``ctx.motion``): each connected piece there stays when it holds a track off the camera motion
  and no more tracks on it than off. The segmenter draws the mover; what a motion detector grows
  around it (the floor it stands on, the place it just left) holds no moving track, while an
  object it carries moves with it. Without the tracks (no motion estimate) nothing is judged.
  The pixels it takes out are counted per frame (``fusion/spill_px``) and in ``metrics.json``
  (``fusion``).

The motion masks are *trusted* — always by default (``fusion.motion_trust`` 0: the mask guard,
:mod:`semslam.guard`, checks the fused mask against the camera motion) — or, with
``fusion.motion_trust`` above 0, while at least that share of their pixels lie on or
near (:data:`TRUST_NEAR_PX`) what the segmenter rejects itself, in the frames that show both
(``fusion.trust_min_px`` motion pixels at least; smoothed from frame to frame; trusted until the
first such frame). A colour-only motion detector on a moving camera fires on much of the static
scene (``lk_vibe`` on the synthetic rooms: 40-75 % of its pixels lie away from the people);
passed through, its noise would
cost the fused mask more than the segmenter's verdict alone, while a detector whose pixels fall
on the segmenter's movers is believed, and a mover the segmenter does not know (a panel, a door)
passes through.

**Otherwise** (no segmenter, no motion detector beside it, or ``fusion.instances: false``): the
union of every detector's mask, with motion confirmation of uncertain regions. A detector may
mark regions of its verdict as *candidates* (:attr:`DynamicMask.candidates`: the ``yolact``
detector's people scoring below ``confirm_below``). With other detectors in the run, each
candidate region joins the fused mask only when at least ``fusion.confirm_overlap`` of it lies in
another detector's mask (motion evidence); the detector's other pixels join as they are. With
one detector, its own verdict (``mask``) is the fused mask.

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
    if len(masks) <= 1 or not any(m.candidates for m in masks):
        for m in masks:
            fused |= m.mask
        return fused
    unsure = []
    for m in masks:
        u = np.zeros(shape, bool)
        for c in m.candidates or []:
            u |= c
        unsure.append(u)
        fused |= m.mask & ~u
    for k, m in enumerate(masks):
        if not m.candidates:
            continue
        others = np.zeros(shape, bool)
        for j, o in enumerate(masks):
            if j != k:
                others |= o.mask & ~unsure[j]
        for c in m.candidates:  # each region on its own: overlapping detections must not vouch for each other
            area = int(c.sum())
            if area and (c & others).sum() >= confirm_overlap * area:
                fused |= c
    return fused


def _bbox(m: np.ndarray) -> tuple[slice, slice] | None:
    """The smallest slices holding every ``True`` of ``m`` (None when it has none)."""
    rows = np.flatnonzero(m.any(axis=1))
    if not len(rows):
        return None
    cols = np.flatnonzero(m.any(axis=0))
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


def _grow(m: np.ndarray, px: int) -> np.ndarray:
    """``m`` grown by ``px`` pixels (a square of side ``2 px + 1``)."""
    if px <= 0 or not m.any():
        return m.copy()
    k = 2 * px + 1
    return cv2.dilate(m.view(np.uint8), np.ones((k, k), np.uint8)).view(bool)


def _surface(zm: np.ndarray, abs_m: float, rel: float) -> tuple[float, float] | None:
    """The median of an instance's depth readings ``zm`` and its gate ``max(abs_m, rel *
    median)``; None when fewer than 20 pixels have a reading."""
    z = zm[np.isfinite(zm) & (zm > 0)]
    if len(z) < 20:
        return None
    med = float(np.median(z))
    return med, max(abs_m, rel * med)


def depth_gate(depth: np.ndarray | None, m: np.ndarray, abs_m: float, rel: float) -> np.ndarray:
    """``m`` without its pixels farther than ``max(abs_m, rel * median)`` from its median depth
    (pixels without depth are kept; ``m`` itself when it has fewer than 20 readings)."""
    if depth is None or depth.shape != m.shape or (abs_m <= 0 and rel <= 0):
        return m
    zm = depth[m]
    surface = _surface(zm, abs_m, rel)
    if surface is None:
        return m
    med, tol = surface
    out = m.copy()
    out[m] = ~(zm > 0) | (np.abs(zm - med) <= tol)  # no reading (0, NaN) kept; +inf is far
    return out


def fuse_instances(masks, instances, shape: tuple[int, int], opts, depth: np.ndarray | None = None, segmenters=None, state: dict | None = None, tracks=None) -> np.ndarray | None:
    """The per-instance fusion of the module docstring, with ``opts`` a :class:`FusionOptions`.

    :param segmenters: the names of the run's segmenters (default: the instances' sources);
        their masks are the segmenters' verdicts, every other mask is motion evidence.
    :param state: a dict kept from frame to frame (the trust in the motion masks); None: this
        frame alone. Each fused frame also leaves there the pixels its spill check took out
        (``spill_px``).
    :param tracks: the frame's tracks as ``(uv, state)``: positions in the frame's pixels and each
        one's verdict (1 on the camera motion, -1 off it; :class:`semslam.motion.CameraMotion`),
        for ``clip_px``; None: no spill is judged.
    :return: the fused mask, or None where it does not apply (no segmenter's mask, or no motion
        mask beside it).
    """
    seg_names = set(segmenters) if segmenters is not None else {i.source for i in instances if i.source}
    segs = [m for m in masks if m.detector in seg_names]
    motion_masks = [m for m in masks if m.detector not in seg_names]
    if not motion_masks or not segs:
        return None
    motion = fuse(motion_masks, shape, opts.confirm_overlap)  # the motion detectors' own fusion
    verdict = np.zeros(shape, bool)  # the segmenters' own dynamic masks, their candidates included
    for s in segs:
        verdict |= s.mask
    trusted = _trust(motion, verdict, opts, state) >= opts.motion_trust
    young = state is not None and state.get("frames", 0) < opts.verdict_frames  # the motion detectors have no (or too few) earlier frames to compare with
    if state is not None:
        state["frames"] = state.get("frames", 0) + 1
    dynamic = verdict.copy()
    if trusted and not young:  # each candidate region of a segmenter joins only where motion confirms it (nothing can in the first frames: the segmenter's verdict stands)
        for s in segs:
            for c in s.candidates or []:
                dynamic &= ~c
        for s in segs:
            for c in s.candidates or []:
                area = int(c.sum())
                if area and int((c & motion).sum()) >= opts.confirm_overlap * area:
                    dynamic |= c
    have = {m.detector for m in segs}
    moving = {c.lower() for c in opts.moving_classes}
    covered = np.zeros(shape, bool)  # every judged instance's pixels
    still = np.zeros(shape, bool)  # the pixels of the instances judged static
    kept = np.zeros(shape, bool)  # the pixels of the instances whose motion pixels stay (partly moving)
    trail = np.zeros(shape, bool)  # beside a dynamic instance, behind it: the background it uncovers
    for inst in instances:
        if inst.source not in have or inst.score < opts.instance_min_score:
            continue
        box = _bbox(inst.mask)
        if box is None:
            continue
        m = inst.mask[box]
        covered[box] |= m
        mover = inst.class_name.lower() in moving
        if mover and 2 * int((verdict[box] & m).sum()) >= int(m.sum()):
            still[box] |= m & ~verdict[box]  # its pixels the segmenter left out (far from its depth) are no motion
            _behind(trail, inst.mask, depth, opts)
            continue  # a mover the segmenter rejects itself: its verdict stands
        region = depth_gate(None if depth is None else depth[box], m, opts.depth_gate_m, opts.depth_gate_rel)
        area = int(region.sum())
        if not area:
            continue
        need = opts.confirm_overlap if mover else opts.instance_overlap
        moved = int((motion[box] & region).sum()) if trusted else 0
        if trusted and moved >= need * area:
            dynamic[box] |= region
            _behind(trail, inst.mask, depth, opts)
        elif moved < opts.veto_cover * area:  # still, or only noisy motion on it: no evidence that a chair moves
            still[box] |= region  # on its own surface: motion in front of it or behind (off its depth) was not judged
        else:  # too little of it moves to move it whole, too much to call noise: its motion pixels stay
            kept[box] |= region
    still &= ~kept  # where instances overlap (a box in front of a bogus wall-sized one) the partly moving one decides
    outside = motion & ~covered & ~trail
    if state is not None:
        state["spill_px"] = 0
    if opts.clip_px > 0 and tracks is not None and outside.any() and dynamic.any():
        # a dynamic instance's motion region beyond what the segmenter draws of it: a piece there
        # stays only on its own evidence (a carried box's tracks move; the floor and trail a
        # motion detector grows around a mover hold none that do)
        spill = _touching(outside, _grow(dynamic, 1)) & ~_grow(dynamic, opts.clip_px)
        if spill.any():
            dropped = _unmoved(spill, *tracks)
            outside &= ~dropped
            if state is not None:
                state["spill_px"] = int(dropped.sum())
    if opts.persist_px > 0 and state is not None:
        prev = state.get("outside")
        state["outside"] = outside.copy()
        outside = _touching(outside, _grow(prev, opts.persist_px)) if prev is not None and prev.shape == shape else outside
    if not trusted:
        outside &= _grow(dynamic, opts.near_px)
    fused = dynamic | outside
    # motion on the judged instances: kept on the dynamic ones (their depth-gated rims), dropped on the static ones
    fused |= motion & covered & ~still if opts.instance_veto else motion & covered
    return fused


def _regions(m: np.ndarray, pick) -> np.ndarray:
    """The connected regions of ``m`` (8-neighbours) that ``pick(box, n, labels)`` keeps: it gets
    the bounding box of ``m`` (the regions are labelled inside it), the number of labels and the
    labels, and returns one bool per label (label 0, the background, is never kept)."""
    out = np.zeros(m.shape, bool)
    box = _bbox(m)
    if box is None:
        return out
    n, labels = cv2.connectedComponents(m[box].view(np.uint8), connectivity=8)
    keep = pick(box, n, labels)
    keep[0] = False
    out[box] = np.take(keep, labels)
    return out


def _unmoved(m: np.ndarray, uv: np.ndarray, state: np.ndarray) -> np.ndarray:
    """The connected regions of ``m`` (8-neighbours) without motion evidence of their own: no
    track off the camera motion in them, or fewer than on it (tracks at ``uv``, verdicts ``state``)."""

    def still(box, n, labels):
        off = on = np.zeros(n, int)
        if len(uv):
            ys, xs = box
            u = np.rint(uv[:, 0]).astype(int) - xs.start
            v = np.rint(uv[:, 1]).astype(int) - ys.start
            inside = (u >= 0) & (v >= 0) & (u < labels.shape[1]) & (v < labels.shape[0])
            lab = labels[v[inside], u[inside]]
            st = state[inside]
            off = np.bincount(lab[st == -1], minlength=n)
            on = np.bincount(lab[st == 1], minlength=n)
        return (off == 0) | (off < on)

    return _regions(m, still)


def _touching(m: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """The connected regions of ``m`` (8-neighbours) that share a pixel with ``ref``."""

    def touching(box, n, labels):
        keep = np.zeros(n, bool)
        keep[labels[m[box] & ref[box]]] = True
        return keep

    return _regions(m, touching)


def _behind(trail: np.ndarray, m: np.ndarray, depth: np.ndarray | None, opts) -> None:
    """Add to ``trail`` the pixels within ``opts.trail_px`` of instance ``m``, outside it, that lie
    behind it (farther than its depth gate from its median depth): the background a mover
    uncovers or is about to cover, where a motion detector fires but nothing moves."""
    px = opts.trail_px
    if px <= 0 or depth is None or depth.shape != m.shape:
        return
    box = _bbox(m)
    if box is None:
        return
    ys, xs = box
    y0, y1 = max(0, ys.start - px), min(m.shape[0], ys.stop + px)
    x0, x1 = max(0, xs.start - px), min(m.shape[1], xs.stop + px)
    sub, d = m[y0:y1, x0:x1], depth[y0:y1, x0:x1]
    surface = _surface(d[sub], opts.depth_gate_m, opts.depth_gate_rel)
    if surface is None:
        return
    med, tol = surface
    far = np.isfinite(d) & (d > med + tol)
    trail[y0:y1, x0:x1] |= _grow(sub, px) & ~sub & far


#: the weight of a frame's share in the smoothed trust (an exponential moving average)
TRUST_RATE = 0.5
#: motion pixels this close (px) to a confident mover count as on it, for the trust
TRUST_NEAR_PX = 10


def _trust(motion: np.ndarray, sure: np.ndarray, opts, state: dict | None) -> float:
    """The share of the motion masks' pixels on (or within :data:`TRUST_NEAR_PX` of) the
    confident movers, in the frames that show one where the masks hold ``trust_min_px`` pixels,
    smoothed over such frames (``state``, :data:`TRUST_RATE`); 1 before the first such frame
    (the motion masks are believed until the segmenter contradicts them)."""
    share = None
    if sure.any():
        n = int(motion.sum())
        if n >= opts.trust_min_px:
            share = int((motion & _grow(sure, TRUST_NEAR_PX)).sum()) / n
    if state is None:
        return 1.0 if share is None else share
    if share is not None:
        last = state.get("trust")
        state["trust"] = share if last is None else (1 - TRUST_RATE) * last + TRUST_RATE * share
    return state.get("trust", 1.0)


def segmenter_names(run, instances) -> set[str]:
    """The run's detectors that segment (implement ``semslam_segment``), and the instances' sources."""
    names = {i.source for i in instances if i.source}
    for c in (getattr(run, "components", None) or {}).get("detector", []):
        if callable(getattr(c, "semslam_segment", None)) and getattr(c, "name", None):
            names.add(c.name)
    return names


def _tracks(ctx) -> tuple[np.ndarray, np.ndarray] | None:
    """The frame's mask-blind tracks (``ctx.motion``) in its own pixels, with their verdicts; None without them."""
    motion = getattr(ctx, "motion", None)
    if motion is None or not motion.ok:
        return None
    return (motion.uv + 0.5) / motion.scale - 0.5, motion.state


@hookimpl(trylast=True)
def semslam_fuse_masks(frame, masks, ctx):
    opts = ctx.run.config.fusion
    if opts.instances and len(masks) > 1:
        instances = list(getattr(ctx, "instances", None) or [])
        state = ctx.run.state.setdefault("fusion", {})
        fused = fuse_instances(masks, instances, frame.shape, opts, frame.depth, segmenter_names(ctx.run, instances), state, _tracks(ctx))
        if fused is not None:
            if getattr(ctx, "metrics", None) is not None:
                ctx.metrics["fusion/spill_px"] = state["spill_px"]  # the spill check's pixels (clip_px)
            return fused
    return fuse(masks, frame.shape, opts.confirm_overlap)


@hookimpl
def semslam_metrics(run):
    """``metrics.json`` ``fusion``: the pixels the spill check (``fusion.clip_px``) took out, over the frames fused per instance."""
    frames = [m["fusion/spill_px"] for m in getattr(run, "frame_metrics", []) if "fusion/spill_px" in m]
    if not frames:
        return None
    return {"fusion": {"frames": len(frames), "spill_px": int(sum(frames))}}
