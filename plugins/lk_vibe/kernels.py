"""Compiled per-pixel loops of lk_vibe (numba): the parts that numpy and OpenCV can only do
as several full passes over the image or the sample stack.

* :func:`classify`: ViBe's match count (one pass over the sample stack, vectorised along
  each row) and ViBe+'s colour-distortion test on the background verdicts;
* :func:`update`: the random conservative update of one precomputed page (self update and
  diffusion) restricted to the allowed pixels;
* :func:`gather_columns`: the model resampling of a full re-warp;
* :func:`depth_change`: the per-pixel rigid reprojection into a past frame and its two depth
  tests (the point moved in; the past frame confirms a static surface or did not see it), and
  optionally the colour the past frame shows there;
* :func:`continuity`: the depth-continuity mask that depth growing labels (with the cut
  pixels' depth taken as 0, without copying the depth);
* :func:`seeded_regions`: the labelled regions holding enough seeds, not too large, as a mask;
* :func:`unknown_far`, :func:`finite_or_zero`: single-pass element-wise helpers (the
  depth-change window's input, the processing depth).

Each computes exactly what its numpy/OpenCV definition does (the same float operations in
the same order and types), so the detector's masks stay bit for bit the same.

All loops are single-threaded and release the GIL (``nogil``), so the run's frame reader
thread can decode meanwhile. Compiled code is cached next to this file.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_JIT = {"cache": True, "nogil": True, "fastmath": False, "boundscheck": False}


@njit(**_JIT)
def classify(
    samples: np.ndarray,  # (C, N, H, W) uint8
    img: np.ndarray,  # (C, H, W) uint8
    thr: np.ndarray,  # (H, W) uint8, matching threshold in L1 units over the channels
    min_matches: int,
    valid: np.ndarray,  # (H, W) bool, or a (0, 0) array for "all valid"
    unit: np.ndarray,  # (C, H, W) float32 mean-colour direction, or (0, 0, 0): no distortion test
    homogeneous: np.ndarray,  # (H, W) bool
    distortion_max2: float,
    out: np.ndarray,  # (H, W) bool: foreground
) -> None:
    C, N, H, W = samples.shape
    check_valid = valid.shape[0] == H
    distortion = unit.shape[0] == C
    count = np.zeros(W, np.int16)
    dist = np.zeros(W, np.int16)
    for y in range(H):
        # row by row, sample by sample: straight loops over x that the compiler vectorises
        count[:] = 0
        t = thr[y]
        for k in range(N):
            dist[:] = 0
            for c in range(C):
                s = samples[c, k, y]
                im = img[c, y]
                for x in range(W):
                    dist[x] += abs(np.int16(s[x]) - np.int16(im[x]))
            for x in range(W):
                count[x] += np.int16(dist[x] < np.int16(t[x]))
        for x in range(W):
            fg = count[x] < min_matches
            if check_valid and not valid[y, x]:
                fg = False
            elif not fg and distortion and homogeneous[y, x]:
                xx = np.float32(0.0)
                xu = np.float32(0.0)
                for c in range(C):
                    v = np.float32(img[c, y, x])
                    xx += v * v
                    xu += v * unit[c, y, x]
                fg = xx - xu * xu > distortion_max2
            out[y, x] = fg


@njit(**_JIT)
def update(
    model: np.ndarray,  # (C, N*H*W) uint8, written in place
    img: np.ndarray,  # (C, H*W) uint8
    allowed: np.ndarray,  # (H*W,) bool
    pix: np.ndarray,  # pixels drawn by the page
    pos: np.ndarray,  # the model slot each of them writes
    inhibit: np.ndarray,  # (H*W,) bool, or (0,): no inhibition
) -> None:
    C = model.shape[0]
    check = inhibit.shape[0] == allowed.shape[0]
    for i in range(pix.shape[0]):
        p = pix[i]
        if not allowed[p] or (check and inhibit[p]):
            continue
        q = pos[i]
        for c in range(C):
            model[c, q] = img[c, p]


@njit(**_JIT)
def gather_columns(src: np.ndarray, idx: np.ndarray, out: np.ndarray) -> None:
    """``out[r, p] = src[r, idx[p]]`` for 2-D ``src``."""
    R = src.shape[0]
    P = idx.shape[0]
    for r in range(R):
        for p in range(P):
            out[r, p] = src[r, idx[p]]


@njit(**_JIT, error_model="numpy")  # numpy's error model: the division below runs without a zero check, so its loop vectorises
def depth_change(
    z: np.ndarray,  # (H, W) float32 current depth, 0 = invalid
    past: np.ndarray,  # (H, W) float32 past depth, 0 = invalid
    zmin: np.ndarray,  # (H, W) float32 past depth eroded (window minimum), 1e4 where unknown
    img: np.ndarray,  # (H, W, 3) uint8 current colour, or (0, 0, 3): no colour test
    past_img: np.ndarray,  # (H, W, 3) uint8 past colour (with img)
    K: np.ndarray,  # (3, 3) float64 intrinsics
    Rt: np.ndarray,  # (3, 3) float64: current -> past rotation (R^T)
    tp: np.ndarray,  # (3,) float64: R^T t
    abs_m: float,
    rel: float,
    static_abs_m: float,
    static_rel: float,
    max_diff: float,
    moved_in: np.ndarray,  # (H, W) bool out: the past frame saw farther than the point all around it
    confirmed: np.ndarray,  # (H, W) bool out: the past frame saw the point where it is (a static surface), or could not see it (outside its view); (0, 0): not wanted
    same: np.ndarray,  # (H, W) bool out: the past frame shows the point's colour where it sees it (L1 over RGB below max_diff; False without img); (0, 0): not wanted
) -> None:
    H, W = z.shape
    colour = img.shape[0] == H
    static = confirmed.shape[0] == H
    with_same = same.shape[0] == H
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tx, ty, tz = tp[0], tp[1], tp[2]
    rx = np.empty(W)
    for x in range(W):
        rx[x] = (x - cx) / fx
    bx, by, bz = Rt[0, 0], Rt[1, 0], Rt[2, 0]
    pzs, fus, fvs = np.empty(W), np.empty(W), np.empty(W)
    for y in range(H):
        ry = (y - cy) / fy
        # R^T ray = a + rx * b, a per row
        ax, ay, az = Rt[0, 1] * ry + Rt[0, 2], Rt[1, 1] * ry + Rt[1, 2], Rt[2, 1] * ry + Rt[2, 2]
        zr = z[y]
        # first the row's projections, branch-free (vectorised; a pixel without depth or behind
        # the past camera gets a meaningless one, never read): the point in the past camera,
        # R^T (d * ray - t), and the past pixel it falls on (+0.5: rounded by truncation)
        for x in range(W):
            d = zr[x]
            pz = (az + rx[x] * bz) * d - tz
            inv = 1.0 / pz
            pzs[x] = pz
            fus[x] = fx * ((ax + rx[x] * bx) * d - tx) * inv + cx + 0.5
            fvs[x] = fy * ((ay + rx[x] * by) * d - ty) * inv + cy + 0.5
        # then the tests, reading the past frame where the point falls
        for x in range(W):
            d = zr[x]
            mi = cf = sm = False
            if d > 0:
                pz, fu, fv = pzs[x], fus[x], fvs[x]
                if not pz > 0:
                    cf = True  # behind the past camera: it could not see the point
                elif not (fu >= 0.0 and fu < W and fv >= 0.0 and fv < H):
                    cf = True  # outside the past view: no evidence either way
                else:
                    u, v = int(fu), int(fv)
                    m = zmin[v, u]
                    mi = (m < 1e4) & (m > pz + abs_m + rel * pz)  # & (not and): no branch on the verdicts
                    if static:
                        q = past[v, u]
                        cf = (q > 0) & (abs(q - pz) <= static_abs_m + static_rel * pz)
                    if colour:
                        diff = 0
                        for c in range(3):
                            diff += abs(np.int32(img[y, x, c]) - np.int32(past_img[v, u, c]))  # int() of a uint8 is unsigned here
                        sm = diff < max_diff
            moved_in[y, x] = mi
            if static:
                confirmed[y, x] = cf
            if with_same:
                same[y, x] = sm


@njit(**_JIT)
def continuity(z: np.ndarray, cut: np.ndarray, abs_m: float, rel: float, out: np.ndarray) -> None:
    """``out[y, x]``: the pixel has depth and no step above ``abs_m + rel * z`` to its right
    and lower neighbours (so 4-connected components of ``out`` are depth-continuous regions),
    with the ``cut`` pixels' depth taken as 0 (no depth: never continuous, and a step from
    their neighbours); ``cut`` (0, 0): none. One pass, without the cut copy of the depth."""
    H, W = z.shape
    with_cut = cut.shape[0] == H
    cur, below = np.empty(W, np.float32), np.empty(W, np.float32)  # the rows' depths, cut pixels at 0
    _cut_row(z, cut, with_cut, 0, below)
    for y in range(H):
        cur, below = below, cur
        last = y + 1 == H
        if not last:
            _cut_row(z, cut, with_cut, y + 1, below)
        o = out[y]
        # branch-free (vectorised): the right step, then the lower one (none on the last row)
        for x in range(W - 1):
            d = cur[x]
            o[x] = (d > 0) & (not abs(cur[x + 1] - d) > abs_m + rel * d)
        o[W - 1] = cur[W - 1] > 0
        if not last:
            for x in range(W):
                d = cur[x]
                o[x] &= not abs(below[x] - d) > abs_m + rel * d


@njit(**_JIT)
def _cut_row(z: np.ndarray, cut: np.ndarray, with_cut: bool, y: int, row: np.ndarray) -> None:
    """Row ``y`` of ``z``, 0 where ``cut`` (with ``with_cut``), into ``row``."""
    zr = z[y]
    if with_cut:
        cr = cut[y]
        for x in range(zr.shape[0]):
            row[x] = np.float32(0.0) if cr[x] else zr[x]
    else:
        row[:] = zr


@njit(**_JIT)
def seeded_regions(
    labels: np.ndarray,  # (H, W) int32 connected-component labels, 0 = background
    n: int,  # number of labels (background included)
    seeds: np.ndarray,  # (H, W) bool
    support: np.ndarray,  # (H, W) bool, or (0, 0): no support test
    min_seeds: float,  # a kept region holds at least this many seeds ...
    max_area: float,  # ... has at most this many pixels ...
    min_support: float,  # ... and support on at least this fraction of them (with support)
    out: np.ndarray,  # (H, W) bool out: the pixels of the kept regions
) -> int:
    """The regions of ``labels`` that hold enough seeds and are not too large, as a mask (the
    bincounts of seeds, areas and support per label and their lookup, in two passes).

    :return: the number of pixels kept.
    """
    H, W = labels.shape
    with_support = support.shape[0] == H
    count = np.zeros(n, np.int64)
    area = np.zeros(n, np.int64)
    backed = np.zeros(n, np.int64)
    for y in range(H):
        # along each run of one label the sums stay in registers (a label's counters in memory
        # would make every pixel wait for the previous one's store)
        lr, sr = labels[y], seeds[y]
        run, a, s, b = lr[0], 0, 0, 0
        for x in range(W):
            lab = lr[x]
            if lab != run:
                area[run] += a
                count[run] += s
                backed[run] += b
                run, a, s, b = lab, 0, 0, 0
            a += 1
            s += sr[x]
            if with_support:
                b += support[y, x]
        area[run] += a
        count[run] += s
        backed[run] += b
    count[0] = backed[0] = 0  # the background (no depth continuity) is no region
    keep = np.zeros(n, np.bool_)
    kept = 0
    for i in range(1, n):
        keep[i] = count[i] >= min_seeds and area[i] <= max_area and (not with_support or backed[i] >= min_support * area[i])
        if keep[i]:
            kept += area[i]
    if kept == 0:
        out[:] = False
        return 0
    for y in range(H):
        for x in range(W):
            out[y, x] = keep[labels[y, x]]
    return kept


@njit(**_JIT)
def unknown_far(z: np.ndarray, far: float, out: np.ndarray) -> None:
    """``out = z`` where ``z > 0``, else ``far`` (float32 arrays), in one pass."""
    H, W = z.shape
    f = np.float32(far)
    for y in range(H):
        for x in range(W):
            d = z[y, x]
            out[y, x] = d if d > 0 else f


@njit(**_JIT)
def finite_or_zero(z: np.ndarray, out: np.ndarray) -> None:
    """``out = z`` where finite, else 0 (float32 arrays; ``z`` may be a strided view), in one pass."""
    H, W = z.shape
    for y in range(H):
        for x in range(W):
            d = z[y, x]
            out[y, x] = d if np.isfinite(d) else np.float32(0.0)
