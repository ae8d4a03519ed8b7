"""Compiled per-pixel loops of lk_vibe (numba): the parts that numpy and OpenCV can only do
as several full passes over the image or the sample stack.

* :func:`classify`: ViBe's match count (one pass over the sample stack, vectorised along
  each row) and ViBe+'s colour-distortion test on the background verdicts;
* :func:`update`: the random conservative update of one precomputed page (self update and
  diffusion) restricted to the allowed pixels;
* :func:`gather_columns`: the model resampling of a full re-warp;
* :func:`depth_change`: the per-pixel rigid reprojection into a past frame and its two depth
  tests (the point moved in; the past frame confirms a static surface or did not see it), and
  optionally the colour the past frame shows there.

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


@njit(**_JIT)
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
    confirmed: np.ndarray,  # (H, W) bool out: the past frame saw the point where it is (a static surface), or could not see it (outside its view)
    same: np.ndarray,  # (H, W) bool out: the past frame shows the point's colour where it sees it (L1 over RGB below max_diff; False without img)
) -> None:
    H, W = z.shape
    colour = img.shape[0] == H
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    rx = np.empty(W)
    for x in range(W):
        rx[x] = (x - cx) / fx
    bx, by, bz = Rt[0, 0], Rt[1, 0], Rt[2, 0]
    for y in range(H):
        ry = (y - cy) / fy
        # R^T ray = a + rx * b, a per row
        ax, ay, az = Rt[0, 1] * ry + Rt[0, 2], Rt[1, 1] * ry + Rt[1, 2], Rt[2, 1] * ry + Rt[2, 2]
        for x in range(W):
            d = z[y, x]
            moved_in[y, x] = False
            confirmed[y, x] = False
            same[y, x] = False
            if not d > 0:
                continue
            # the point in the past camera: R^T (d * ray - t)
            pz = (az + rx[x] * bz) * d - tp[2]
            if not pz > 0:
                confirmed[y, x] = True  # behind the past camera: it could not see the point
                continue
            inv = 1.0 / pz
            fu = fx * ((ax + rx[x] * bx) * d - tp[0]) * inv + cx + 0.5
            fv = fy * ((ay + rx[x] * by) * d - tp[1]) * inv + cy + 0.5
            if not (fu >= 0.0 and fu < W and fv >= 0.0 and fv < H):
                confirmed[y, x] = True  # outside the past view: no evidence either way
                continue
            u, v = int(fu), int(fv)
            m = zmin[v, u]
            moved_in[y, x] = (m < 1e4) and (m > pz + abs_m + rel * pz)
            q = past[v, u]
            confirmed[y, x] = q > 0 and abs(q - pz) <= static_abs_m + static_rel * pz
            if colour:
                diff = 0
                for c in range(3):
                    diff += abs(np.int32(img[y, x, c]) - np.int32(past_img[v, u, c]))  # int() of a uint8 is unsigned here
                same[y, x] = diff < max_diff


@njit(**_JIT)
def continuity(z: np.ndarray, abs_m: float, rel: float, out: np.ndarray) -> None:
    """``out[y, x]``: the pixel has depth and no step above ``abs_m + rel * z`` to its right
    and lower neighbours (so 4-connected components of ``out`` are depth-continuous regions)."""
    H, W = z.shape
    for y in range(H):
        for x in range(W):
            d = z[y, x]
            ok = d > 0
            if ok:
                t = abs_m + rel * d
                if x + 1 < W and abs(z[y, x + 1] - d) > t:
                    ok = False
                elif y + 1 < H and abs(z[y + 1, x] - d) > t:
                    ok = False
            out[y, x] = ok
