"""The mask guard: every frame's dynamic mask is a claim, checked against the camera's motion.

The pipeline runs it between the fuser and the odometry (``guard`` in the run config). It
holds the mask-blind camera motion of :mod:`semslam.motion` (tracks followed from the
previous frame, each on or off the camera motion) and decides per rigid segment — the
regions of the depth image bounded by depth discontinuities — not per pixel:

* **fill**: a segment that the proposed mask covers for at least ``fill`` of its area, or
  that holds tracks off the camera motion where the mask touches it, is dynamic as a whole
  (a flat mover sliding sideways is masked entire, not along its leading edges) — unless
  ``static_tracks`` confirmed static tracks lie on its part outside the claim (a mover that
  depth joins to the table it stands at): the proposal's own pixels are then kept as they are;
* **release**: the proposal's other pixels are judged per connected piece: a piece whose
  own tracks agree with the camera motion (``static_tracks`` of them, ``static_share`` on it,
  each for ``confirm_frames`` frames in a row and not off it in the last ``release_quiet``
  frames: a mover that slows or stops passes for static a few frames later, long before it
  is known to stay) is removed: the evidence there is consistent with the camera, and a mask
  may only remove evidence that is not. A piece with no evidence either way is kept as
  proposed;
* **memory**: the final mask is carried into the next frame with the estimated motion and
  each frame's depth; a carried segment that showed motion evidence in ``hold_min_frames``
  frames stays dynamic until it has shown none for ``release_frames`` frames (a mover that
  pauses stays masked; a one-frame false alarm is not remembered). A carried piece that the
  current evidence covers in part (``memory_overlap``) is dropped where what is seen now lies
  behind the carried surface (``memory_depth``: the mover left, this is its trail) and kept
  where the surface is still there (a mover the detector lost while it moves on); on a segment
  that static evidence keeps from being filled whole, the carried pixels join the mask
  (``memory_out``); with a segmenter in the run both stay off (they lowered the fused masks'
  F1 on the evaluation kinds). A segment masked whole
  stays whole while the proposal covers more than ``continue_cover`` of it and no track on it
  is confirmed static (``continue_fill``);
* **uncovered** (``uncovered_gap_m``): a masked pixel where the last frame's final mask,
  carried into this frame by the memory's warp, lies on a surface nearer than what is seen now
  by more than ``uncovered_gap_m`` + ``uncovered_gap_rel`` x its depth is background that a
  mover left uncovered: it is not masked, nor carried on (the proposal's own pixels there go
  too, where their depth is the uncovered one: not a mover's edge that shares the guard
  pixel). A depth-change detector fires on it, and a fill or the memory would keep it for many
  frames (the trail of a sliding panel). It needs the memory (``memory``). With a segmenter in
  the run it stays off: the fuser drops the motion behind its movers itself (``fusion.trail_px``),
  and there it lowered the tuning set's fused mask F1 a little;
* **look-ahead** (``lookahead``, the pipeline's first ``lookahead_frames`` frames): a frame is
  re-decided (:meth:`MaskGuard.revise`) once the next frames are checked: its segments whose
  tracks then moved off the camera motion are added, whole when that evidence reaches far
  enough, else where it reaches; and in a frame nothing claimed yet (the first frame: no motion
  can be seen in it) the segments that the next frames' masks, carried back with the camera
  motion, meet at the depth they hold (``lookahead_carry``: the mover was already there);
* **dense release** (``dense_release``): a masked piece that a segmenter's class verdict alone
  claims (``dense_semantic`` of it; no motion detector marks it), with no track off the camera
  motion inside it and no motion in the memory's last ``release_frames`` frames, is released when its
  depth, moved with the mask-blind poses into the frames ``dense_frames`` back, meets what those
  frames saw: they saw ``dense_known`` of it, and saw through it (a reading beyond the point:
  what stands there now was elsewhere then) on at most ``dense_moved_px`` pixels per pixel of
  its outline. A plain surface holds no track to release it (a chair a segmenter takes for a
  person); a mover is seen through at its leading edge, and one that paused is kept by the
  memory;
* **specks**: a connected piece of the mask smaller than ``min_piece_px`` (pixels of a 640 x
  480 frame, scaled with the input's area) that holds no track off the camera motion and no
  pixel that only a segmenter claims is dropped: a flicker of colour or depth noise, which
  costs the odometry little either way but fills the frames without movers with false alarms.
  With a segmenter in the run, whose instances vouch for the movers it knows, the limit is
  ``min_piece_px_segmented`` instead;
* **floor**: when the mask would leave less than ``static_floor`` of the frame's valid depth,
  the segments with the weakest evidence are released until it does not (a mask must not
  starve the odometry);
* **support**: when the mask would remove more than ``max_support_loss`` of the tracks that
  carry the camera motion, the segments holding most of them are released (a mask must not
  steer the camera).

* **pose check** (``pose_check``, run by the pipeline after this module's decisions, on an
  odometry backend that implements ``trial_pose``): the pose the checked mask gives is compared
  with the pose without any mask, and the unmasked one is used where it agrees clearly better
  with the mask-blind motion, in its step from the last pose and in where it lies
  (``semslam.pipeline._pose_check``).

Structure — segments larger than ``structure_fraction`` of the image (floor, walls, a mover
standing on the floor joins it) — is filled only on strong evidence: ``strong_tracks`` tracks
off the camera motion, ``strong_share`` of its tracks (a large flat mover); so is a segment
that the proposal did not touch. A mask from a detector that declares ``exact_mask = True`` (``oracle``: the
ground truth) is not checked. Every decision is counted per frame (``ctx.metrics``,
``guard/...``), summed into ``metrics.json`` and logged (``metrics/guard/...`` scalars, masks
under ``world/camera/image/guard/``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from semslam.geometry import resize_nearest
from semslam.motion import CameraMotion, MotionOptions, MotionTracker, lift, project, seen_through

#: per-frame counters the pipeline sums into metrics.json's "guard" entry
COUNTERS = ("filled", "released", "held", "floor_released", "support_released", "revised", "dense_released", "specks", "uncovered", "stopped")
QUIET_NEVER = 1000  # the quiet count of a masked pixel that never showed motion evidence
SPECK_AREA = 640 * 480  # the image area guard.min_piece_px and min_piece_px_segmented are given for (scaled to the input's)


@dataclass
class _Ahead:
    """What a look-ahead revision of one frame needs (``guard.lookahead``): its segments and tracks."""

    proposal: np.ndarray  # the proposed mask (full size)
    P: np.ndarray  # ... at the guard resolution
    radius: int  # how far a moving track is evidence (guard px)
    labels: np.ndarray  # depth segments (guard resolution)
    final: np.ndarray  # the decided mask (guard resolution)
    valid: np.ndarray  # valid depth (guard resolution)
    open_: np.ndarray  # per segment: may still be filled (not dynamic, not static by its tracks, nothing static beside the claim)
    structure: np.ndarray  # per segment: larger than structure_fraction
    ids: np.ndarray  # the frame's tracks ...
    tl: np.ndarray  # ... the segment each lies on
    vi: np.ndarray  # ... its pixel (guard resolution)
    ui: np.ndarray
    on: np.ndarray  # ... on the camera motion (the support the mask must leave)
    off_ids: np.ndarray  # ids of the tracks off the camera motion in this frame, away from depth edges
    depth: np.ndarray  # depth (guard resolution) ...
    pose: np.ndarray  # ... and the mask-blind camera pose: later masks are carried back with them ...
    moved_ok: bool  # ... while each later frame's motion from its previous one is known
    K: object  # intrinsics at the guard resolution


@dataclass
class GuardDecision:
    """What the guard did to one frame's mask (processing resolution counts, full-size mask)."""

    mask: np.ndarray
    counts: dict[str, int] = field(default_factory=dict)
    static_share: float = 1.0
    support_loss: float = 0.0
    checked: bool = True
    released: np.ndarray | None = None  # proposed pixels taken out (full size)
    added: np.ndarray | None = None  # pixels added beyond the proposal (full size)
    ahead: _Ahead | None = field(default=None, repr=False)  # with guard.lookahead: what MaskGuard.revise needs


def _move_pixels(mask: np.ndarray, depth: np.ndarray, K, T: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pixels of ``mask`` that have depth, lifted with ``depth``, moved by ``T`` (their
    camera's points into the target camera's frame) and projected with ``K`` into an image of
    ``shape``: the source rows and columns, and the target rows, columns and depths of the ones
    that land in front of the camera and inside the image."""
    vs, us = np.nonzero(mask & (depth > 0))
    X, _ = lift(np.stack([us, vs], 1).astype(np.float64), depth, K, 0.0, np.inf)
    Y = X @ T[:3, :3].T + T[:3, 3]
    u, v, front = project(Y, K)
    u, v = np.rint(u).astype(int), np.rint(v).astype(int)
    h, w = shape
    ok = front & (u >= 0) & (v >= 0) & (u < w) & (v < h)
    return vs[ok], us[ok], v[ok], u[ok], Y[ok, 2]


def _down_mask(mask: np.ndarray, size: tuple[int, int], any_px: bool = False) -> np.ndarray:
    """``mask`` at ``size``: a pixel is set where enough of its area is (``any_px``: any of it)."""
    if (mask.shape[1], mask.shape[0]) == size:
        return mask.copy()
    return cv2.resize(mask.view(np.uint8) * np.uint8(255), size, interpolation=cv2.INTER_AREA) >= (1 if any_px else 96)


def _at_depth(small: np.ndarray, small_depth: np.ndarray, depth: np.ndarray, abs_m: float, rel: float) -> tuple[np.ndarray, np.ndarray]:
    """The rows and columns of the full-size pixels under the pixels of the guard-size mask
    ``small`` (nearest-neighbour upsampling) whose own ``depth`` lies within ``abs_m + rel * d`` of
    that guard pixel's depth ``d``; worked out on those pixels only where the guard size divides
    the full one."""
    H, W = depth.shape
    h, w = small.shape
    if H % h or W % w:
        d = resize_nearest(np.where(small, small_depth, np.float32(0)), (W, H))
        return np.nonzero((d > 0) & (np.abs(depth - d) <= abs_m + rel * d))
    gy, gx = np.nonzero(small)
    ky, kx = H // h, W // w
    rows = (gy * ky)[:, None, None] + np.arange(ky)[None, :, None]  # n x ky x 1
    cols = (gx * kx)[:, None, None] + np.arange(kx)[None, None, :]  # n x 1 x kx
    d = small_depth[gy, gx][:, None, None]
    near = (d > 0) & (np.abs(depth[rows, cols] - d) <= abs_m + rel * d)
    return np.broadcast_to(rows, near.shape)[near], np.broadcast_to(cols, near.shape)[near]


def _background_shows(n_bg: np.ndarray, n_mv: np.ndarray, o) -> np.ndarray:
    """Per label, whether background shows through what the memory carries there: at least
    ``static_tracks`` of its tracks follow the camera motion and never left it lately (``n_bg``),
    ``static_share`` of those and the tracks that moved lately (``n_mv``)."""
    return (n_bg >= o.static_tracks) & (n_bg >= o.static_share * np.maximum(n_bg + n_mv, 1))


def _pixels(uv: np.ndarray, f: float, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Column and row, on the guard's ``w x h`` grid, of track positions ``uv`` (motion px; ``f``: guard px per motion px)."""
    u = np.clip(np.rint((uv[:, 0] + 0.5) * f - 0.5).astype(int), 0, w - 1)
    v = np.clip(np.rint((uv[:, 1] + 0.5) * f - 0.5).astype(int), 0, h - 1)
    return u, v


def _disks(shape: tuple[int, int], vi: np.ndarray, ui: np.ndarray, r: int) -> np.ndarray:
    """Bool mask of the disks of radius ``r`` around the pixels (``vi``, ``ui``): where moving tracks are evidence."""
    E = np.zeros(shape, np.uint8)
    if len(vi):
        E[vi, ui] = 1
        E = cv2.dilate(E, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    return E > 0


def _specks(mask: np.ndarray, min_px: float, v_off: np.ndarray, u_off: np.ndarray, semantic: np.ndarray | None) -> tuple[np.ndarray, int]:
    """The connected pieces (8-neighbours) of ``mask`` smaller than ``min_px`` pixels that hold
    no track off the camera motion (at ``v_off``, ``u_off``) and no pixel of ``semantic``, and
    how many they are."""
    _, comp, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    small = stats[:, cv2.CC_STAT_AREA] < min_px
    if len(v_off):
        small[comp[v_off, u_off]] = False
    if semantic is not None:
        small[np.unique(comp[semantic & mask])] = False
    small[0] = False  # the background
    n = int(small.sum())
    return (small[comp] if n else np.zeros(mask.shape, bool)), n


def depth_segments(depth: np.ndarray, valid: np.ndarray, step_abs: float, step_rel: float) -> tuple[np.ndarray, np.ndarray]:
    """Label the regions of ``depth`` bounded by depth discontinuities (4-connected; 0: no segment).

    Neighbours are apart when their depths differ by more than ``step_abs + step_rel * depth``.
    Returns the labels and the area of each label.
    """
    d = np.where(valid, depth, 0).astype(np.float32)
    tol = step_abs + step_rel * d
    edge = np.zeros(d.shape, bool)
    dx = np.abs(d[:, 1:] - d[:, :-1]) > np.minimum(tol[:, 1:], tol[:, :-1])
    dy = np.abs(d[1:, :] - d[:-1, :]) > np.minimum(tol[1:, :], tol[:-1, :])
    edge[:, :-1] |= dx
    edge[:-1, :] |= dy
    n, labels = cv2.connectedComponents((valid & ~edge).astype(np.uint8), connectivity=4)
    areas = np.bincount(labels.ravel(), minlength=n)
    areas[0] = 0
    return labels, areas


def motion_options(options) -> MotionOptions:
    """The mask-blind motion's options out of the run config's ``guard`` section."""
    return MotionOptions(**{k: getattr(options, k) for k in MotionOptions.__dataclass_fields__ if hasattr(options, k)})


class MaskGuard:
    """Checks each frame's proposed dynamic mask against the mask-blind camera motion.

    :param options: the run config's ``guard`` section (:class:`semslam.config.GuardOptions`).
    """

    def __init__(self, options) -> None:
        self.opt = options
        self.tracker = MotionTracker(motion_options(options))
        self._prev_mask: np.ndarray | None = None  # the previous final mask (processing resolution)
        self._prev_hold: np.ndarray | None = None  # frames since its pixels last showed motion evidence
        self._prev_seen: np.ndarray | None = None  # frames in which its pixels showed motion evidence (capped)
        self._prev_depth: np.ndarray | None = None
        self._prev_quiet: np.ndarray | None = None  # frames since its pixels last showed motion (tracks off the camera motion, depth seen through)
        self._dense_hist: list[tuple[np.ndarray, np.ndarray]] = []  # (depth, mask-blind pose) of the last frames, newest first (dense_release)

    # -- motion (before the detectors) ------------------------------------------------------------

    def observe(self, frame, start_pose: np.ndarray) -> CameraMotion:
        """Track the frame and estimate the camera motion, blind to every mask."""
        return self.tracker.track(frame.index, frame.rgb, frame.depth, frame.intrinsics, start_pose)

    # -- the check (after the fuser) --------------------------------------------------------------

    def check(self, frame, proposal: np.ndarray, motion: CameraMotion | None, exact: bool = False, semantic: np.ndarray | None = None, segmented: bool = False) -> GuardDecision:
        """The mask the odometry gets: ``proposal`` with its claims checked (see the module doc).

        :param semantic: the proposal's pixels that only a segmenter's class verdict claims (no
            motion detector's mask): the pieces the dense check may release (``dense_release``)
            and the speck rule leaves alone (``min_piece_px``). None: no such pixels.
        :param segmented: the run has a segmenter (``yolact``): the memory's depth rules
            (``memory_depth``, ``memory_out``) and the uncovered rule stay off, as measured (see the options), and a
            piece no instance or moving track vouches for must reach ``min_piece_px_segmented``.
        """
        if exact or frame.depth is None or motion is None:
            self._remember(None, None, None, None)
            self._dense_hist = []
            return GuardDecision(proposal, {k: 0 for k in COUNTERS}, checked=False)
        o = self.opt
        tsize = self.tracker.size
        f = float(getattr(o, "segment_scale", 1.0))
        size = (max(8, int(round(tsize[0] * f))), max(8, int(round(tsize[1] * f))))
        f = size[0] / tsize[0]  # guard pixels per motion pixel
        K = self.tracker.K.scaled(*size)
        depth = np.array(resize_nearest(frame.depth, size), dtype=np.float32)  # a copy of its own (kept for the next frames)
        valid = np.isfinite(depth) & (depth > self.tracker.opt.depth_min) & (depth < self.tracker.opt.depth_max)
        P = _down_mask(proposal, size)
        labels, areas = depth_segments(depth, valid, o.step_abs_m, o.step_rel)
        nl = len(areas)
        total = float(size[0] * size[1])
        # tracks per segment
        h, w = depth.shape
        if motion.tracked:
            ui, vi = _pixels(motion.uv, f, w, h)
            tl = labels[vi, ui]
        else:
            ui = vi = tl = np.zeros(0, int)
        st = motion.state if motion.ok else np.zeros(len(tl), np.int8)
        confirmed = (st == 1) & (motion.static_age >= o.confirm_frames)  # on the camera motion for a few frames in a row
        n_in = np.bincount(tl[confirmed], minlength=nl)
        # a track off the camera motion near a depth discontinuity is most often one that an
        # occluding edge drags along, not a mover: only the ones away from every edge are evidence
        if len(tl) and o.edge_px > 0:
            near_edge = cv2.distanceTransform((labels > 0).astype(np.uint8), cv2.DIST_L2, 3)[vi, ui] <= o.edge_px * f
        else:
            near_edge = np.zeros(len(tl), bool)
        off = (st == -1) & ~near_edge
        n_out = np.bincount(tl[off], minlength=nl)
        n_in[0] = n_out[0] = 0
        n = n_in + n_out
        moving = (n_out >= o.min_moving_tracks) & (n_out >= o.moving_share * np.maximum(n, 1))
        static_ok = (n >= o.static_tracks) & (n_out <= (1.0 - o.static_share) * n)
        cover = np.bincount(labels[P], minlength=nl)
        cover[0] = 0
        structure = areas > o.structure_fraction * total
        # the motion evidence reaches this far: a segment is filled when the proposal and the
        # surroundings of its moving tracks cover enough of it, else only those parts are kept
        r = max(1, int(round(o.evidence_px * f)))
        S = P | _disks(P.shape, vi[off], ui[off], r)
        # memory: the last frame's mask moved into this frame
        zeros = np.zeros(P.shape, np.int32)
        C, hold, seen, quiet, pred = self._carried(depth, valid, motion, K) if o.memory else (np.zeros_like(P), zeros, zeros, zeros + QUIET_NEVER, None)
        left = depth > pred * (1.0 + o.memory_depth) if o.memory_depth > 0 and pred is not None and not segmented else None  # the carried surface is no longer there
        C_raw = C.copy() if o.dense_release else C  # everything carried (the dense check's quiet counts cover the whole last mask)
        # a segment the last frame's mask covered (fill share) that the proposal still covers in
        # part stays dynamic whole: a flat mover's interior, which looks static to the detectors
        # (it lies where the mover's own surface was), does not drop out while its edges are seen
        was_dyn = C & (hold < o.release_frames) & (seen >= 1)
        kept_before = np.bincount(labels[was_dyn], minlength=nl) >= o.fill * np.maximum(areas, 1) if o.continue_fill else np.zeros(nl, bool)
        if C.any() and S.any():
            # a mover still in evidence needs no memory: the memory would only add the trail of
            # where it was; it is kept for carried pieces that the current evidence left
            nc, comp = cv2.connectedComponents(C.astype(np.uint8), connectivity=8)
            seen_now = np.bincount(comp[S & C], minlength=nc) >= o.memory_overlap * np.maximum(np.bincount(comp.ravel(), minlength=nc), 1)
            seen_now[0] = False
            gone = seen_now[comp]
            if left is not None:  # ... where it left: what is seen there now lies behind the carried surface
                gone &= left
            C = C & ~gone
        c_cover = np.bincount(labels[C], minlength=nl)
        c_hold = np.bincount(labels[C], weights=hold[C], minlength=nl) / np.maximum(c_cover, 1)
        c_seen = np.bincount(labels[C], weights=seen[C], minlength=nl) / np.maximum(c_cover, 1)
        c_cover[0] = 0
        touched = (cover > 0) | (c_cover > 0)
        proposed = cover >= o.fill * np.maximum(areas, 1)
        # remembered: what the memory covers enough of, that showed motion in a few frames and not too long ago
        carried = (c_cover >= o.fill * np.maximum(areas, 1)) & (c_hold < o.release_frames) & (c_seen >= o.hold_min_frames)
        # static evidence beyond the claim: tracks on the camera motion on the part of a segment
        # the proposal does not cover (a mover merged in depth with the table it stands at; the
        # memory does not shield a segment from it)
        if len(tl):
            n_free = np.bincount(tl[(st == 1) & ~P[vi, ui]], minlength=nl)
            PC = P | C
            if o.beside_px > 0:  # the carried mask is the last one moved with the estimated motion: a paused mover's rim may fall just outside it
                PC = cv2.dilate(PC.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * o.beside_px + 1,) * 2)) > 0
            n_free_c = np.bincount(tl[(st == 1) & ~PC[vi, ui]], minlength=nl)  # a paused mover's own tracks are static: only those beside it count
        else:
            n_free = n_free_c = np.zeros(nl, int)
        fillable = n_free < o.static_tracks
        reach = np.bincount(labels[S], minlength=nl) >= o.fill_support * np.maximum(areas, 1)
        # the fill's hysteresis: still covered for continue_cover by the proposal, no track on it confirmed static
        n_in_inner = np.bincount(tl[confirmed & ~near_edge], minlength=nl)  # tracks on an occluding edge say little about either side
        continued = kept_before & (cover > o.continue_cover * np.maximum(areas, 1)) & ~static_ok & (n_in_inner == 0)
        claimed = moving | (proposed & ~static_ok) | continued
        # strong track evidence (many tracks, nearly all off the camera motion) makes a segment
        # dynamic whatever its size and whether the proposal saw it: a large flat mover
        strong = (n_out >= o.strong_tracks) & (n_out >= o.strong_share * np.maximum(n, 1))
        active = fillable & ((~structure & touched & (reach | continued) & claimed) | strong)
        local = ~structure & ~active & ~static_ok & moving  # moving, but the evidence covers only part of it
        # what the memory carries is released where background shows through: tracks inside it
        # that follow the camera motion and never moved (a paused mover's own tracks moved a
        # short while ago; the background a mover uncovered has only tracks that never did)
        if len(tl):
            inC = C[vi, ui]
            recent = motion.moved_recently < 30
            n_bg = np.bincount(tl[inC & (st == 1) & ~recent], minlength=nl)
            n_mv = np.bincount(tl[inC & recent], minlength=nl)
        else:
            n_bg = n_mv = np.zeros(nl, int)
        shows_bg = _background_shows(n_bg, n_mv, o)
        held = ~structure & ~active & ~local & (n_free_c < o.static_tracks) & carried & ~shows_bg
        dyn = active | held
        dyn[0] = False
        counts = {k: 0 for k in COUNTERS}
        # evidence strength for the fallbacks: tracks > proposal > memory
        strength = np.where(active & moving, 3.0 + n_out, np.where(active, 1.0 + cover / np.maximum(areas, 1), 0.5))
        # the proposal's pixels outside the dynamic segments (on structure, without depth, on a
        # segment the proposal only touches) are judged piece by piece: a piece is released when
        # its own tracks follow the camera motion (static evidence beside it, on the same
        # segment, does not release it: a mover merged in depth with the table it passes)
        keep_px = P & ~(dyn[labels] & (labels > 0))
        pieces_n, pieces = cv2.connectedComponents(keep_px.astype(np.uint8), connectivity=8)
        if pieces_n > 1 and len(tl):
            pl = pieces[vi, ui]
            settled = confirmed & (motion.moved_recently >= o.release_quiet)  # static now, and not off the camera motion lately (the count is never negative: 0 keeps every confirmed track)
            p_in = np.bincount(pl[settled], minlength=pieces_n)
            p_out = np.bincount(pl[off], minlength=pieces_n)
            p_n = p_in + p_out
            p_static = (p_n >= o.static_tracks) & (p_out <= (1.0 - o.static_share) * p_n)
            p_static[0] = False
            if p_static.any():
                gone = p_static[pieces]
                counts["released"] += int(p_static.sum())
                keep_px &= ~gone
        # beside static evidence the memory's recent pixels are kept too
        partial = ~structure & ~dyn & ~static_ok & ~fillable & (c_cover > 0)
        partial[0] = False
        remembered = C & (hold < o.release_frames) & (seen >= o.hold_min_frames) & partial[labels]
        keep_px |= remembered
        # a mover that stopped where its segment joins static surfaces (a box on the floor): its
        # carried pieces stay while their own tracks moved lately (off the camera motion in the last
        # 30 frames) and do not say background (on the camera motion and never off it lately); the
        # static evidence beside them on the segment does not release them
        stopped_out = None  # the carried pieces of a mover that stopped (memory_pieces), shown beyond the proposal
        if o.memory_pieces and not segmented and len(tl) and C.any():
            stopped = C & (hold < o.release_frames) & (seen >= o.memory_pieces_seen) & ~keep_px & ~(dyn[labels] & (labels > 0))
            if left is not None:
                stopped &= ~left
            if stopped.any():
                n_c, lab_c = cv2.connectedComponents(stopped.astype(np.uint8), connectivity=8)
                pc = lab_c[vi, ui]
                bg = np.bincount(pc[(st == 1) & ~recent], minlength=n_c)
                mv = np.bincount(pc[recent], minlength=n_c)
                stays = (mv >= o.min_moving_tracks) & ~_background_shows(bg, mv, o)
                stays[0] = False
                stopped_out = stays[lab_c]
                keep_px |= stopped_out
                counts["stopped"] = int(stays.sum())
        local[0] = False
        keep_px |= S & local[labels]
        dyn_px = dyn[labels] & (labels > 0)
        # dense release: a masked piece that no track says moves, whose depth meets what the
        # frames dense_frames back saw there (plain surfaces, which hold no track: a chair a
        # segmenter takes for a person)
        if o.dense_release:
            moved_now = np.zeros(P.shape, bool)  # motion evidence of this frame, for the quiet count
            dense = self._dense_checks(depth, motion, K)
            if dense and semantic is not None and (dyn_px | keep_px).any():
                released, moved_now = self._dense_release(dyn_px | keep_px, _down_mask(semantic, size), dense, C_raw, quiet, vi[off], ui[off], r)
                if released.any():
                    counts["dense_released"] += int(cv2.connectedComponents(released.astype(np.uint8), connectivity=8)[0] - 1)
                    dyn &= ~(np.bincount(labels[released], minlength=nl) >= np.maximum(areas, 1) * 0.5)
                    dyn[0] = False
                    keep_px &= ~released
                    dyn_px = dyn[labels] & (labels > 0) & ~released
        # floor: the odometry keeps at least static_floor of the valid depth
        nvalid = max(int(valid.sum()), 1)

        def static_share() -> float:
            return float((valid & ~dyn_px & ~keep_px).sum()) / nvalid

        share = static_share()
        if share < o.static_floor:
            for lab in np.flatnonzero(dyn)[np.argsort(strength[dyn], kind="stable")]:
                dyn[lab] = False
                counts["floor_released"] += 1
                dyn_px = dyn[labels] & (labels > 0)
                share = static_share()
                if share >= o.static_floor:
                    break
            if share < o.static_floor and keep_px.any():
                keep_px[:] = False
                counts["floor_released"] += 1
                share = static_share()
        # support: the mask must not take away most of the camera motion's tracks
        loss = 0.0
        if motion.ok and len(tl):
            on = st == 1
            masked_on = (dyn_px | keep_px)[vi, ui] & on
            total_on = int(on.sum())
            loss = float(masked_on.sum()) / max(total_on, 1)
            if loss > o.max_support_loss:
                per = np.bincount(tl[masked_on], minlength=nl)
                for lab in np.argsort(-per, kind="stable"):
                    if per[lab] == 0 or loss <= o.max_support_loss:
                        break
                    if dyn[lab]:
                        dyn[lab] = False
                        counts["support_released"] += 1
                        dyn_px = dyn[labels] & (labels > 0)
                        masked_on = (dyn_px | keep_px)[vi, ui] & on
                        loss = float(masked_on.sum()) / max(total_on, 1)
                if loss > o.max_support_loss and keep_px.any():
                    keep_px[:] = False
                    counts["support_released"] += 1
                    dyn_px = dyn[labels] & (labels > 0)
                    loss = float((dyn_px[vi, ui] & on).sum()) / max(total_on, 1)
                share = static_share()
        # uncovered: a masked pixel where the last frame's mask, carried here with the mask-blind
        # motion (the memory's warp), lay on a surface far nearer than what is seen now is the
        # background a mover just left uncovered: static, whatever the claims around it say
        bare = None  # the pixels found uncovered
        if o.uncovered_gap_m > 0 and pred is not None and motion.ok and not segmented:
            found = (dyn_px | keep_px) & valid & (pred > 0) & (depth > pred + (o.uncovered_gap_m + o.uncovered_gap_rel * pred))
            if found.any():
                bare = found
                counts["uncovered"] = int(found.sum())
                dyn_px &= ~found
                keep_px &= ~found
        # specks: a small piece of the mask that no track off the camera motion and no pixel
        # only a segmenter claims vouches for is noise (a colour or depth flicker), not a mover
        min_piece = (o.min_piece_px_segmented if segmented else o.min_piece_px) * P.size / SPECK_AREA  # guard px (the limits are set for 640 x 480)
        if min_piece > 0 and (dyn_px | keep_px).any():
            claims = None if semantic is None else _down_mask(semantic, size, any_px=True)
            dropped, n_specks = _specks(dyn_px | keep_px, min_piece, vi[off], ui[off], claims)
            if n_specks:
                counts["specks"] += n_specks
                keep_px &= ~dropped
                dyn_px &= ~dropped
        counts["filled"] = int((dyn & active).sum())
        counts["held"] = int((dyn & held).sum())
        # the full-size mask: the proposal where it is kept, whole dynamic segments added
        final_small = dyn_px | keep_px
        full = proposal.shape
        kept_region = resize_nearest(cv2.dilate(final_small.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool), full[::-1])
        if bare is not None:  # the proposal's own pixels there go too, those at the depth found uncovered (not a mover's edge in the same guard pixel)
            kept_region[_at_depth(bare, depth, frame.depth, o.step_abs_m, o.step_rel)] = False
        added = dyn_px  # what is masked at full size beyond the proposal: whole dynamic segments ...
        if o.memory_out and not segmented:
            shown = remembered & keep_px & ~P  # ... and the memory's pixels beside the proposal, still there
            if left is not None:
                shown &= ~left
            added = dyn_px | shown
        if stopped_out is not None:
            added = added | (stopped_out & keep_px & ~P)
        mask = (proposal & kept_region) | resize_nearest(added, full[::-1])  # one upsampling: nearest-neighbour upsampling commutes with the union
        # memory for the next frame: a pixel counts as seen moving (and restarts its hold count)
        # where the proposal or a moving track's surroundings claimed it, not where a fill only
        # extended the claim
        evidence = final_small & S
        new_hold = np.where(evidence, 0, hold + 1).astype(np.int32)
        new_seen = np.where(evidence, np.minimum(seen + 1, 1000), seen).astype(np.int32)
        new_quiet = None
        if o.dense_release:
            new_quiet = np.where(moved_now, 0, np.where(C_raw, np.minimum(quiet + 1, QUIET_NEVER), QUIET_NEVER)).astype(np.int32)
            self._dense_hist = [(depth, motion.pose.copy()), *self._dense_hist][: max(o.dense_frames)] if motion.ok else []
        self._remember(final_small, new_hold, depth, new_seen, new_quiet)
        ahead = None
        if (o.lookahead or 0) > 0:  # None (the backend's choice) is resolved by the pipeline
            open_ = fillable & ~dyn & ~static_ok
            open_[0] = False
            # every track the frame holds: the ones followed into it and the ones started on it
            # (the first frame has only those), each where it lies in this frame
            ids = motion.ids if len(motion.ids) == len(tl) else np.full(len(tl), -1, np.int64)
            off_ids = ids[off]
            if len(motion.new_ids):
                nu, nv = _pixels(motion.new_uv, f, w, h)
                ui, vi = np.concatenate([ui, nu]), np.concatenate([vi, nv])
                tl = np.concatenate([tl, labels[nv, nu]])
                ids = np.concatenate([ids, motion.new_ids])
                st = np.concatenate([st, np.zeros(len(nu), np.int8)])
            ahead = _Ahead(proposal, P, r, labels, final_small, valid, open_, structure, ids, tl, vi, ui, st == 1, off_ids, depth, motion.pose.copy(), motion.ok, K)
        return GuardDecision(mask, counts, share, loss, True, proposal & ~mask, mask & ~proposal, ahead)

    def revise(self, decision: GuardDecision, later: list[GuardDecision]) -> GuardDecision:
        """Re-decide a frame once the next frames are known (``guard.lookahead``), with two kinds
        of later evidence:

        * a segment whose tracks then moved off the camera motion (``min_moving_tracks`` of
          them, ``moving_share`` of the segment's tracks; structure only on ``strong_tracks`` /
          ``strong_share``) was a mover in this frame too: added whole when the proposal and the
          surroundings of those tracks cover ``fill_support`` of it (or on strong evidence),
          else only where they do;
        * with ``lookahead_carry``, the later frames' masks carried back into this frame with
          the mask-blind poses and their depth: where this frame's depth agrees with a carried
          point (within ``step_abs_m + step_rel * depth``), the mover was already there (a
          mover in the first frame, before any motion could be seen). A segment (not
          structure) that such pixels cover for ``fill`` of its area is added whole; lone
          agreeing pixels are not (on a wall a mover passes close to, the depth agrees by
          coincidence).

        Additions go best evidence first, within the floor and the support limit. Nothing is
        released; the guard's memory is not changed."""
        rec = decision.ahead
        if rec is None or not later:
            return decision
        o = self.opt
        nl = len(rec.open_)
        areas = np.bincount(rec.labels.ravel(), minlength=nl)
        candidates: list[tuple[float, np.ndarray]] = []  # (evidence strength, pixels to add) at the guard resolution
        off = [d.ahead.off_ids for d in later if d.ahead is not None and len(d.ahead.off_ids)]
        if off and len(rec.ids):
            flagged = np.isin(rec.ids, np.concatenate(off))
            n_all = np.bincount(rec.tl, minlength=nl)
            n_later = np.bincount(rec.tl[flagged], minlength=nl)
            n_later[0] = 0
            moving = (n_later >= o.min_moving_tracks) & (n_later >= o.moving_share * np.maximum(n_all, 1))
            strong = (n_later >= o.strong_tracks) & (n_later >= o.strong_share * np.maximum(n_all, 1))
            add = rec.open_ & ((moving & ~rec.structure) | strong)
            if add.any():
                # as for a fill: the proposal and the surroundings of those tracks must cover enough of the segment
                S = rec.P | _disks(rec.P.shape, rec.vi[flagged], rec.ui[flagged], rec.radius)
                whole = strong | (np.bincount(rec.labels[S], minlength=nl) >= o.fill_support * np.maximum(areas, 1))
                for lab in np.flatnonzero(add):
                    seg = rec.labels == lab
                    candidates.append((2.0 + float(n_later[lab]), seg if whole[lab] else seg & S))
        if o.lookahead_carry and not rec.P.any():  # only where the detectors saw nothing yet: a later mask's false alarm carried back would spread
            back = self._carried_back(rec, later) & ~rec.final
            if back.any():
                cover = np.bincount(rec.labels[back], minlength=nl)
                cover[0] = 0
                whole = rec.open_ & ~rec.structure & (cover >= o.fill * np.maximum(areas, 1))
                for lab in np.flatnonzero(whole):
                    candidates.append((1.0 + cover[lab] / areas[lab], rec.labels == lab))
        if not candidates:
            return decision
        nvalid = max(int(rec.valid.sum()), 1)
        total_on = max(int(rec.on.sum()), 1)
        small = rec.final.copy()
        on_masked = rec.on & small[rec.vi, rec.ui]
        added = 0
        for _, px in sorted(candidates, key=lambda c: -c[0]):  # the best evidence first
            trial = small | px
            if float((rec.valid & ~trial).sum()) / nvalid < o.static_floor:
                continue
            trial_on = rec.on & trial[rec.vi, rec.ui]
            if float(trial_on.sum()) / total_on > o.max_support_loss:
                continue
            small, on_masked = trial, trial_on
            added += 1
        if not added:
            return decision
        mask = decision.mask | resize_nearest(small & ~rec.final, decision.mask.shape[::-1])
        counts = dict(decision.counts)
        counts["revised"] = counts.get("revised", 0) + added
        share = float((rec.valid & ~small).sum()) / nvalid
        loss = float(on_masked.sum()) / total_on
        return GuardDecision(mask, counts, share, loss, True, rec.proposal & ~mask, mask & ~rec.proposal, rec)

    def _carried_back(self, rec: _Ahead, later: list[GuardDecision]) -> np.ndarray:
        """The later frames' final masks moved back into ``rec``'s frame (lifted with their depth,
        moved with the mask-blind poses, projected) where ``rec``'s own depth agrees with the
        carried point: the surface a later mask covers was there already."""
        o = self.opt
        out = np.zeros(rec.final.shape, bool)
        to_rec = np.linalg.inv(rec.pose)
        for d in later:  # in frame order, as far as the chain of poses from this frame holds
            a = d.ahead
            if a is None or not a.moved_ok or a.final.shape != out.shape:
                break
            if not a.final.any():
                continue
            _, _, v, u, z = _move_pixels(a.final & a.valid, a.depth, a.K, to_rec @ a.pose, out.shape)
            agree = rec.valid[v, u] & (np.abs(rec.depth[v, u] - z) <= o.step_abs_m + o.step_rel * z)
            out[v[agree], u[agree]] = True
        if out.any():  # the forward warp's holes closed
            out = (cv2.morphologyEx(out.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) > 0) & rec.valid
        return out

    def _remember(self, mask, hold, depth, seen, quiet=None) -> None:
        self._prev_mask, self._prev_hold, self._prev_depth, self._prev_seen, self._prev_quiet = mask, hold, depth, seen, quiet

    def _dense_checks(self, depth: np.ndarray, motion: CameraMotion, K) -> list[tuple[np.ndarray, np.ndarray]]:
        """This frame's depth moved into each frame ``dense_frames`` back with the mask-blind poses
        (:func:`semslam.motion.seen_through`): per pixel whether that frame saw the place
        (``known``) and whether it saw through it (``moved``)."""
        o = self.opt
        if not motion.ok:
            return []
        out = []
        for back in o.dense_frames:
            if back > len(self._dense_hist):
                return out
            d_old, pose_old = self._dense_hist[back - 1]
            out.append(seen_through(depth, K, np.linalg.inv(pose_old) @ motion.pose, d_old, o.inlier_abs_m, o.inlier_rel))
        return out

    def _dense_release(self, masked, semantic, dense, carried, quiet, v_off, u_off, radius) -> tuple[np.ndarray, np.ndarray]:
        """The pieces of ``masked`` that the dense check finds static: claimed by a segmenter
        alone (``semantic`` holds ``dense_semantic`` of the piece: a motion detector's claim is
        evidence of motion of its own), no track off the camera
        motion on them, no motion in the last ``release_frames`` frames where the memory carries
        them (a mover that paused stays masked), and in every checked earlier frame (all of
        ``dense_frames``) at least ``dense_known`` of the piece seen and at most
        ``dense_moved_px`` pixels per outline pixel seen through. Only the piece's inside counts:
        the rounding of the projection puts a one-pixel seam of any object's outline on the
        background behind it, and a track on the outline (a corner against the background)
        drifts along it. Also returns this frame's motion evidence on the pieces for the memory's
        quiet count: the seen-through pixels of the pieces that fail on them, and the
        surroundings (``radius``) of the tracks off the camera motion inside a piece."""
        o = self.opt
        n, comp = cv2.connectedComponents(masked.astype(np.uint8), connectivity=8)
        area = np.bincount(comp.ravel(), minlength=n)
        inner = cv2.erode(masked.astype(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE) > 0
        perim = np.bincount(comp[masked & ~inner], minlength=n)
        core = cv2.erode(masked.astype(np.uint8), np.ones((5, 5), np.uint8), borderType=cv2.BORDER_REPLICATE) > 0
        ok = np.bincount(comp[semantic & masked], minlength=n) >= o.dense_semantic * np.maximum(area, 1)
        ok[0] = False
        evidence = np.zeros(masked.shape, bool)
        if len(v_off):
            inside = core[v_off, u_off]
            ok &= np.bincount(comp[v_off[inside], u_off[inside]], minlength=n) == 0
            evidence |= _disks(masked.shape, v_off[inside], u_off[inside], radius) & masked
        recent = carried & (quiet < o.release_frames)
        ok &= np.bincount(comp[recent], minlength=n) <= 0.1 * area
        moving = np.zeros(n, bool)
        moved_any = np.zeros(masked.shape, bool)
        for known, moved in dense:
            mv = moved & inner
            moved_any |= mv
            moving |= np.bincount(comp[mv], minlength=n) > o.dense_moved_px * perim
            ok &= np.bincount(comp[known], minlength=n) >= o.dense_known * np.maximum(area, 1)
        moving[0] = False
        ok &= ~moving & (len(dense) == len(o.dense_frames))
        return ok[comp] & masked, evidence | (moved_any & moving[comp])

    def _carried(self, depth, valid, motion: CameraMotion, K) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The previous final mask moved into this frame (its pixels lifted with the previous
        depth, moved by the camera motion, projected), each carried pixel's hold, seen and quiet
        counts, and its depth as carried (0 where nothing is carried)."""
        C = np.zeros(depth.shape, bool)
        hold = np.zeros(depth.shape, np.int32)
        seen = np.zeros(depth.shape, np.int32)
        quiet = np.full(depth.shape, QUIET_NEVER, np.int32)
        pred = np.zeros(depth.shape, np.float32)
        if self._prev_mask is None or not self._prev_mask.any():
            return C, hold, seen, quiet, pred
        vs, us, v, u, z = _move_pixels(self._prev_mask, self._prev_depth, K, np.linalg.inv(motion.T_prev_cur), depth.shape)
        if not len(vs):
            return C, hold, seen, quiet, pred
        C[v, u] = True
        pred[v, u] = z
        hold[v, u] = self._prev_hold[vs, us]
        seen[v, u] = self._prev_seen[vs, us]
        if self._prev_quiet is not None:
            quiet[v, u] = self._prev_quiet[vs, us]
        k = np.ones((3, 3), np.uint8)
        Cd = cv2.morphologyEx(C.astype(np.uint8), cv2.MORPH_CLOSE, k) > 0  # the forward warp's holes closed, its outline kept
        holes = Cd & ~C
        hold[holes] = cv2.dilate(hold.astype(np.float32), k).astype(np.int32)[holes]  # a hole takes a neighbour's count
        seen[holes] = cv2.dilate(seen.astype(np.float32), k).astype(np.int32)[holes]
        quiet[holes] = cv2.erode(quiet.astype(np.float32), k).astype(np.int32)[holes]  # the most recent motion of a neighbour
        pred[holes] = cv2.dilate(pred, k)[holes]
        return Cd & valid, hold, seen, quiet, pred
