"""Tests of the lk_vibe plugin: each ViBe+ mechanism on small crafted images, the LK global
motion, the moving-camera detector on a crafted pan sequence, and registration."""

from __future__ import annotations

import cv2
import numpy as np
import pluggy
import pytest

import semslam.hookspecs
from semslam.context import FrameContext
from semslam.errors import ConfigError, PluginError
from semslam.eval import MaskCounts
from semslam.logitems import FrameLog
from semslam.types import DynamicMask, Frame, Intrinsics
from semslam_plugins import lk_vibe
from semslam_plugins.lk_vibe import (
    LKViBeDetector,
    LKViBeRGBDDetector,
    MotionEstimator,
    PlainViBeDetector,
    ViBe,
    ViBeConfig,
    ViBePlus,
    ViBePlusConfig,
)
from semslam_plugins.lk_vibe.motion import apply_homography, max_corner_displacement
from semslam_plugins.lk_vibe.pan import pan_sequence, texture
from semslam_plugins.lk_vibe.vibe import area_open, fill_holes


def flat(h: int = 40, w: int = 40, value=(100, 120, 140)) -> np.ndarray:
    img = np.empty((h, w, 3), np.uint8)
    img[:] = value
    return img


def noisy(img: np.ndarray, rng: np.random.Generator, sigma: float = 2.0) -> np.ndarray:
    return np.clip(img.astype(np.float32) + rng.normal(0, sigma, img.shape), 0, 255).astype(np.uint8)


# -- ViBe+ mechanisms ---------------------------------------------------------------------------


def test_blinking_pixel_is_excluded_from_updating():
    rng = np.random.default_rng(0)
    bg = flat()
    levels = []
    for blink_max in (30, 10_000):  # with blinking detection, and with it effectively off
        v = ViBePlus(ViBePlusConfig(blink_max=blink_max), seed=1)
        v.apply(bg)
        for i in range(12):
            img = noisy(bg, rng)
            if i % 2 == 0:
                img[20, 20] = (250, 10, 10)  # the pixel flips between foreground and background
            res = v.apply(img)
        assert not res.foreground[20, 20]  # the last frame shows it as background ...
        levels.append((bool(res.updating[20, 20]), int(v.blink[20, 20]), bool(res.updating[5, 5])))
    (excluded, level, steady), (excluded_off, _, _) = levels
    assert level > 30 and excluded  # ... yet it may not update the model
    assert not steady  # a steady background pixel still updates
    assert not excluded_off  # without the blinking rule it would have updated


def test_hole_is_filled_in_both_masks_and_large_holes_stay():
    fg = np.zeros((60, 60), bool)
    fg[10:40, 10:40] = True
    fg[20:23, 20:23] = False  # a 9 px hole
    fg[28:36, 28:36] = False  # a 64 px hole
    assert fill_holes(fg, 20)[21, 21] and not fill_holes(fg, 20)[30, 30]
    assert fill_holes(fg, 50)[21, 21] and not fill_holes(fg, 50)[30, 30]
    assert fill_holes(fg, 64)[30, 30]
    # background touching the image border is not a hole, however small
    edge = np.zeros((20, 20), bool)
    edge[0:5, 1:5] = True
    edge[0, 2] = False
    assert not fill_holes(edge, 50)[0, 2]

    # through the model: a foreground square with a 3x3 background hole
    v = ViBePlus(seed=0)
    bg = flat()
    v.apply(bg)
    img = bg.copy()
    img[10:30, 10:30] = (250, 250, 250)
    img[19:22, 19:22] = bg[0, 0]
    res = v.apply(img)
    assert not res.foreground[20, 20]
    assert res.segmentation[20, 20] and res.updating[20, 20]


def test_small_blob_is_dropped_from_segmentation_only():
    v = ViBePlus(seed=0)
    bg = flat()
    v.apply(bg)
    img = bg.copy()
    img[5:7, 5:7] = (250, 250, 250)  # 4 px: dropped
    img[25:29, 25:29] = (250, 250, 250)  # 16 px: kept
    res = v.apply(img)
    assert res.foreground[5, 5] and not res.segmentation[5, 5]
    assert res.updating[5, 5]  # the updating mask keeps it: no model update under it
    assert res.segmentation[26, 26]
    m = np.zeros((10, 10), bool)
    m[1, 1] = True
    assert not area_open(m, 2).any() and area_open(m, 1).any()


def test_ghost_dissolves_over_frames():
    rng = np.random.default_rng(3)
    bg = flat(32, 32)
    first = bg.copy()
    first[12:20, 12:20] = (240, 30, 200)  # present at initialisation, gone afterwards
    v = ViBePlus(seed=2)
    v.apply(first)
    areas = []
    for _ in range(250):
        areas.append(int(v.apply(noisy(bg, rng)).foreground[12:20, 12:20].sum()))
    # the inner 6x6 is a ghost at first (the rim was sampled from its background neighbours) ...
    assert areas[0] >= 30
    assert areas[-1] <= 3  # ... and it has dissolved by diffusion from its border
    assert np.mean(areas[:10]) > np.mean(areas[100:110]) > np.mean(areas[-10:])


def test_ghost_persists_without_diffusion():
    """Control for the ghost test: with diffusion off, nothing eats the ghost."""
    rng = np.random.default_rng(3)
    bg = flat(32, 32)
    first = bg.copy()
    first[12:20, 12:20] = (240, 30, 200)
    v = ViBePlus(ViBePlusConfig(diffusion=False), seed=2)
    v.apply(first)
    for _ in range(250):
        res = v.apply(noisy(bg, rng))
    assert res.foreground[12:20, 12:20].sum() >= 30


def test_adaptive_threshold_rises_on_noisy_texture():
    rng = np.random.default_rng(0)
    tex = (rng.random((40, 40, 3)) > 0.5).astype(np.uint8) * 200 + 20  # pixel-level texture
    v_tex, v_flat = ViBePlus(seed=0), ViBePlus(seed=0)
    v_tex.apply(tex)
    v_flat.apply(flat())
    for _ in range(16):
        v_tex.apply(noisy(tex, rng, 25.0))
        v_flat.apply(noisy(flat(), rng, 2.0))
    r_tex, r_flat = v_tex.radius, v_flat.radius
    assert np.allclose(r_flat, 20.0, atol=0.3)  # clamped at the published floor
    assert r_tex.mean() > 30.0 and r_tex.max() <= 40.0 + 0.3
    # the fixed-radius ViBe ignores the spread
    plain = ViBe(seed=0)
    plain.apply(tex)
    assert np.all(plain.threshold == int(round(20 * 4.5)))


def test_color_distortion_rejects_a_hue_change_of_equal_brightness():
    bg = flat(30, 30, (120, 120, 120))
    img = bg.copy()
    img[10:20, 10:20] = (150, 95, 115)  # L1 distance 60 < 90: plain colour matching says background
    on, off = ViBePlus(seed=0), ViBePlus(ViBePlusConfig(color_distortion=False), seed=0)
    for v in (on, off):
        v.apply(bg)
    assert on.apply(img).foreground[12:18, 12:18].all()
    assert not off.apply(img).foreground[12:18, 12:18].any()


def test_gradient_inhibits_diffusion_at_the_background_border():
    v = ViBePlus(seed=0)
    bg = flat(30, 30)
    v.apply(bg)
    img = bg.copy()
    img[:, 15:] = (250, 250, 250)  # a strong edge: background left, foreground right
    v._image = img
    planes = v.planes(img)
    no_update = np.zeros((30, 30), bool)
    no_update[:, 15:] = True
    inhibit = v._inhibit_diffusion(planes, ~no_update, no_update)
    assert inhibit[:, 14].all() and not inhibit[:, :13].any()
    v2 = ViBePlus(ViBePlusConfig(inhibit_gradient=None), seed=0)
    v2.apply(bg)
    assert v2._inhibit_diffusion(planes, ~no_update, no_update) is None


def test_shift_moves_the_model_exactly_and_refreshes_entering_pixels():
    rng = np.random.default_rng(0)
    v = ViBePlus(seed=0)
    v.apply(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8))
    old = v.samples.copy()
    new_img = np.full((24, 32, 3), 7, np.uint8)
    v.shift(3, -2, new_img)
    assert np.array_equal(v.samples[..., 0:22, 3:32], old[..., 2:24, 0:29])
    assert np.all(v.samples[..., :, 0:3] == 7) and np.all(v.samples[..., 22:, :] == 7)


def test_initialisation_samples_come_from_the_3x3_neighbourhood():
    img = np.arange(16 * 16, dtype=np.uint8).reshape(16, 16)
    v = ViBe(ViBeConfig(color=False), seed=0)
    v.initialise(img)
    s = v.samples[0].astype(int)  # (N, H, W)
    ys, xs = np.mgrid[0:16, 0:16]
    dy, dx = s // 16 - ys, s % 16 - xs
    assert np.abs(dy).max() <= 1 and np.abs(dx).max() <= 1
    assert len(np.unique(s[:, 8, 8])) > 3  # not a copy of the centre


def test_random_update_is_conservative_and_deterministic():
    rng = np.random.default_rng(0)
    bg = flat()
    a, b = ViBePlus(seed=5), ViBePlus(seed=5)
    frames = [noisy(bg, rng) for _ in range(5)]
    obj = frames[-1].copy()
    obj[10:30, 10:30] = (250, 250, 250)
    for v in (a, b):
        v.apply(bg)
        for f in frames:
            v.apply(f)
        v.apply(obj)
    assert np.array_equal(a.samples, b.samples)
    # foreground pixels never wrote their value into their own model
    inner = a.samples[:, :, 14:26, 14:26]
    assert not np.any(np.all(inner == 250, axis=0))


# -- LK global motion ---------------------------------------------------------------------------


def _grey(rgb: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def test_motion_estimator_recovers_the_pan_and_flags_the_mover():
    frames = list(pan_sequence(frames=3, width=320, height=240, square=60, pan=(4.0, 1.5), square_velocity=(-5.0, 4.0)))
    me = MotionEstimator()
    gm = me.estimate(_grey(frames[1].rgb), _grey(frames[2].rgb))
    assert gm.ok and len(gm.p0) >= 60
    T = np.array([[1, 0, -4.0], [0, 1, -1.5], [0, 0, 1.0]])
    assert max_corner_displacement(np.linalg.inv(T) @ gm.H, 320, 240) < 0.3
    assert abs(gm.median_flow - np.hypot(4.0, 1.5)) < 0.2
    on_square = frames[1].gt_dynamic[np.rint(gm.p0[:, 1]).astype(int), np.rint(gm.p0[:, 0]).astype(int)]
    assert gm.moving[~on_square].mean() < 0.05
    assert gm.moving[on_square].sum() >= 2 and gm.moving[on_square].mean() > 0.5


def test_corners_are_spread_over_the_grid():
    me = MotionEstimator()
    pts = me.corners(_grey(texture(240, 320, seed=1)))
    assert len(pts) > 100
    hist, _, _ = np.histogram2d(pts[:, 0], pts[:, 1], bins=(4, 4), range=((0, 320), (0, 240)))
    assert hist.min() > 0.3 * hist.mean()


def test_parallax_tracks_are_static_when_depth_explains_them():
    rng = np.random.default_rng(0)
    K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    n = 80
    uv = rng.uniform([10, 10], [150, 110], (n, 2))
    z = rng.choice([1.0, 4.0], n)  # two depth layers: a homography cannot explain both
    X = np.c_[(uv[:, 0] - 80) * z / 200, (uv[:, 1] - 60) * z / 200, z]
    X2 = X + np.array([0.05, 0.0, 0.0])  # camera moves 5 cm to the left
    uv2 = (X2[:, :2] / X2[:, 2:]) * 200 + np.array([80, 60])
    uv2[:5] += np.array([6.0, -4.0])  # five movers
    me = MotionEstimator()
    ok = me._rigid_consistent(uv.astype(np.float32), uv2.astype(np.float32), z.astype(np.float32), K)
    assert ok[5:].mean() > 0.95 and not ok[:5].any()


def test_apply_homography_roundtrip():
    H = np.array([[1.01, 0.02, 3.0], [-0.01, 0.99, -2.0], [1e-5, 0, 1]])
    p = np.array([[10.0, 20.0], [100.0, 50.0]], np.float32)
    back = apply_homography(np.linalg.inv(H), apply_homography(H, p))
    assert np.allclose(back, p, atol=1e-3)


# -- the detectors ------------------------------------------------------------------------------


def _f1(detector, frames, skip: int = 30) -> float:
    counts = MaskCounts()
    for i, f in enumerate(frames):
        m = detector.detect(f.rgb)
        assert m.dtype == bool and m.shape == f.gt_dynamic.shape
        if i >= skip:
            counts.add(m, f.gt_dynamic)
    return counts.scores()["f1"]


def test_moving_square_is_found_under_camera_pan():
    frames = list(pan_sequence(frames=60, width=320, height=240, square=53, pan=(5.0, 1.6), square_velocity=(-4.0, 3.0), seed=0))
    f1_lk = _f1(LKViBeDetector({}), frames)
    f1_plain = _f1(PlainViBeDetector({}), frames)
    assert f1_lk >= 0.7
    assert f1_plain < 0.3 and f1_plain < f1_lk / 2


def test_static_camera_uses_the_frame_directly():
    rng = np.random.default_rng(0)
    bg = texture(120, 160, seed=4)
    d = LKViBeDetector({"process_scale": 1.0})
    for i in range(6):
        img = noisy(bg, rng, 1.0)
        img[40:60, 20 + 8 * i : 40 + 8 * i] = (250, 20, 20)
        m = d.detect(img)
    assert d.last["status"] == "direct"
    assert m[45:55, 65:75].all() and m.mean() < 0.1


def test_tracking_failure_restarts_the_model():
    d = LKViBeDetector({"process_scale": 1.0})
    d.detect(texture(120, 160, seed=1))
    m = d.detect(flat(120, 160))  # nothing to track
    assert d.last["status"] == "restarted" and not m.any()


def test_detectors_are_deterministic():
    frames = list(pan_sequence(frames=8, width=160, height=120, seed=3))
    outs = []
    for _ in range(2):
        d = LKViBeDetector({"process_scale": 1.0, "seed": 4})
        outs.append([d.detect(f.rgb) for f in frames])
    assert all(np.array_equal(a, b) for a, b in zip(*outs))


def _pan_rgbd(frames: int = 4):
    intr = Intrinsics(200.0, 200.0, 80.0, 60.0, 160, 120)
    for i, f in enumerate(pan_sequence(frames=frames, width=160, height=120)):
        yield Frame(i, i / 30, f.rgb, np.full((120, 160), 2.0, np.float32), intr)


@pytest.mark.parametrize("run_vibe", ["always", "auto"])
def test_hook_returns_a_mask_and_logs_intermediates(run_vibe):
    d = LKViBeRGBDDetector({"process_scale": 1.0, "run_vibe": run_vibe})
    for frame in _pan_rgbd():
        log = FrameLog()
        ctx = FrameContext(run=None, frame=frame, log=log)  # type: ignore[arg-type]
        out = d.semslam_detect_dynamic(frame=frame, ctx=ctx)
    assert isinstance(out, DynamicMask) and out.detector == "lk_vibe_rgbd" and out.mask.shape == (120, 160)
    paths = {item.path: item.kind for item in log.items}
    vibe_masks = ("foreground", "segmentation", "updating")
    expected = {
        "detectors/lk_vibe_rgbd/tracks/inliers": "points2d",
        "detectors/lk_vibe_rgbd/tracks/inliers_flow": "lines2d",
        "detectors/lk_vibe_rgbd/tracks/outliers": "points2d",
        "detectors/lk_vibe_rgbd/prev_compensated": "image",
        "detectors/lk_vibe_rgbd/depth_moved_in": "mask",
        "detectors/lk_vibe_rgbd/inlier_ratio": "scalar",
        "detectors/lk_vibe_rgbd/median_flow_px": "scalar",
        "detectors/lk_vibe_rgbd/compensated": "scalar",
        "detectors/lk_vibe_rgbd/ms": "scalar",
    }
    if run_vibe == "always":
        expected.update({f"detectors/lk_vibe_rgbd/{m}": "mask" for m in vibe_masks})
    for p, kind in expected.items():
        assert paths.get(p) == kind, p
    assert "detectors/lk_vibe_rgbd/final" not in paths  # the result itself: the pipeline logs it every frame
    if run_vibe == "auto":  # depth growing made the mask: ViBe+ was not run
        assert d.last["status"] == "depth" and not any(f"detectors/lk_vibe_rgbd/{m}" in paths for m in vibe_masks)
    # nothing is collected when recording is off
    off = FrameLog(enabled=False)
    d.semslam_detect_dynamic(frame=frame, ctx=FrameContext(run=None, frame=frame, log=off))  # type: ignore[arg-type]
    assert off.items == []
    # nor on frames whose intermediates are muted (recording.intermediates_every)
    muted = FrameLog(muted=("detectors/",))
    d.semslam_detect_dynamic(frame=frame, ctx=FrameContext(run=None, frame=frame, log=muted))  # type: ignore[arg-type]
    assert muted.items == [] and not muted.wants("detectors/lk_vibe_rgbd") and muted.wants("world/camera")


def test_skipping_vibe_under_depth_growing_leaves_the_mask_unchanged():
    frames = _parallax_frames()
    masks = {}
    for mode in ("always", "auto"):
        d = LKViBeRGBDDetector({"process_scale": 1.0, "run_vibe": mode})
        masks[mode] = [d.detect(img, depth, intr) for img, depth, _, intr in frames]
        assert d.last["status"] == ("depth" if mode == "auto" else "compensated")
    assert sum(m.sum() for m in masks["auto"]) > 0  # the mover is found
    for a, b in zip(masks["always"], masks["auto"]):
        np.testing.assert_array_equal(a, b)
    # without depth, or when an option needs its verdicts, the auto mode runs ViBe+
    for options, use_depth in (({}, False), ({"grow_support": 0.2}, True)):
        d = LKViBeRGBDDetector({"process_scale": 1.0, **options})
        for img, depth, _, intr in frames[:4]:
            d.detect(img, depth if use_depth else None, intr if use_depth else None)
        assert d.last["status"] in ("compensated", "direct") and d.last["vibe"] is not None
    # depth that stops mid-run: the skipped ViBe+ model starts on the first frame without it
    d = LKViBeRGBDDetector({"process_scale": 1.0})
    for img, depth, _, intr in frames[:4]:
        d.detect(img, depth, intr)
    assert d.last["status"] == "depth"
    img = frames[4][0]
    d.detect(img)
    assert d.last["status"] == "initialised"
    d.detect(frames[5][0])
    assert d.last["status"] in ("compensated", "direct")


def test_options_are_validated():
    with pytest.raises(ConfigError, match="lk_vibe"):
        LKViBeDetector({"process_scale": 3})
    with pytest.raises(ConfigError):
        LKViBeDetector({"vibe": {"n_samples": 20, "bogus": 1}})
    d = LKViBeDetector({"vibe": {"subsampling": 7}, "motion": {"method": "usac"}})
    assert d.cfg.vibe.subsampling == 7 and d.cfg.vibe.n_samples == 20
    assert LKViBeDetector.Config().vibe.subsampling == 5 and PlainViBeDetector.Config().vibe.subsampling == 16
    with pytest.raises(PluginError, match="uint8"):
        ViBe().apply(np.zeros((4, 4, 3), np.float32))


# -- registration -------------------------------------------------------------------------------


def _registry():
    from semslam.registry import Registry, get_plugin_manager

    try:
        return Registry(get_plugin_manager())
    except PluginError:  # another built-in plugin is broken or missing: register this one alone
        pm = pluggy.PluginManager("semslam")
        pm.add_hookspecs(semslam.hookspecs)
        pm.register(lk_vibe, name="lk_vibe")
        return Registry(pm)


def test_plugin_registers_its_detectors():
    reg = _registry()
    for name, cls in (("lk_vibe", LKViBeDetector), ("lk_vibe_rgbd", LKViBeRGBDDetector), ("vibe", PlainViBeDetector), ("mog2", lk_vibe.MOG2Detector), ("knn", lk_vibe.KNNDetector)):
        info = reg.get("detector", name)
        assert info.cls is cls and info.summary
    det = reg.create("detector", "lk_vibe", {"process_scale": 1.0})
    assert isinstance(det, LKViBeDetector) and det.cfg.process_scale == 1.0


@pytest.mark.parametrize("name", ["mog2", "knn", "vibe"])
def test_baselines_run(name):
    det = _registry().create("detector", name, {})
    frames = list(pan_sequence(frames=5, width=160, height=120))
    masks = [det.detect(f.rgb) for f in frames]
    assert all(m.dtype == bool and m.shape == (120, 160) for m in masks)


def _parallax_frames(n: int = 40, square_z: float = 2.0, square_y: int = 30, band_top: int = 80):
    """Camera translating sideways over two depth layers (far wall at 4 m, a near band at
    1 m from row ``band_top`` down): a homography explains one layer only. A square at
    ``square_z`` moves on its own."""
    import cv2

    h, w, f, tx = 120, 160, 200.0, 0.012  # 0.6 px/frame far, 2.4 px/frame near
    far = texture(h, w + 200, seed=11)
    near = texture(40, w + 200, seed=12)
    obj = texture(20, 20, seed=13, blur=0.6)[..., ::-1]
    intr = Intrinsics(f, f, (w - 1) / 2, (h - 1) / 2, w, h)
    frames = []
    for i in range(n):
        img = np.empty((h, w, 3), np.uint8)
        for layer, z, rows in ((far, 4.0, slice(0, h)), (near, 1.0, slice(band_top, 120))):
            sx = 20 + f * tx * i / z
            crop = cv2.warpAffine(layer, np.float32([[1, 0, -sx], [0, 1, 0]]), (w, layer.shape[0]), flags=cv2.INTER_LINEAR)
            img[rows] = crop[: rows.stop - rows.start]
        depth = np.full((h, w), 4.0, np.float32)
        depth[band_top:] = 1.0
        gt = np.zeros((h, w), bool)
        ox, oy = 20 + (3 * i) % 110, square_y
        img[oy : oy + 20, ox : ox + 20] = obj
        depth[oy : oy + 20, ox : ox + 20] = square_z
        gt[oy : oy + 20, ox : ox + 20] = True
        frames.append((img, depth, gt, intr))
    return frames


def test_lk_vibe_is_algorithm_1_on_colour_alone():
    # the paper's method: the same masks with and without depth; the RGB-D variant uses it
    frames = _parallax_frames()[:8]
    a, b, c = LKViBeDetector({"process_scale": 1.0}), LKViBeDetector({"process_scale": 1.0}), LKViBeRGBDDetector({"process_scale": 1.0})
    differs = False
    for img, depth, _, intr in frames:
        np.testing.assert_array_equal(a.detect(img, depth, intr), b.detect(img))
        differs |= not np.array_equal(c.detect(img, depth, intr), b.last["final"])
    assert differs and LKViBeDetector.Config().use_depth is False and LKViBeRGBDDetector.Config().use_depth is True


def test_depth_explains_parallax_that_the_homography_misses():
    frames = _parallax_frames()
    rates, recalls = {}, {}
    for use_depth in (False, True):
        d = LKViBeRGBDDetector({"process_scale": 1.0})
        counts = MaskCounts()
        for i, (img, depth, gt, intr) in enumerate(frames):
            m = d.detect(img, depth if use_depth else None, intr if use_depth else None)
            if i >= 15:
                counts.add(m, gt)
        rates[use_depth] = counts.fp / (counts.fp + counts.tn)
        recalls[use_depth] = counts.scores()["recall"]
    assert rates[False] > 0.02  # the near band shows through without depth ...
    assert rates[True] < 0.5 * rates[False]  # ... and depth explains most of it
    assert recalls[True] > 0.6


def test_depth_change_seeds_grow_to_the_whole_mover():
    # compared with the previous frame only, the depth change marks the square's leading strip
    # (3 of its 20 px per frame); the depth-connected region grown from it is the whole square
    # (without the static cut: the square's interior overlaps its own past position one frame back)
    frames = _parallax_frames()
    d = LKViBeRGBDDetector({"process_scale": 1.0, "veto_gap": 1, "grow_cut_static": False})
    final, seeds = MaskCounts(), MaskCounts()
    for i, (img, depth, gt, intr) in enumerate(frames):
        m = d.detect(img, depth, intr)
        if i >= 15:
            final.add(m, gt)
            seeds.add(d.last["depth_new"], gt)
    assert seeds.scores()["precision"] > 0.95 and seeds.scores()["recall"] < 0.4
    assert final.scores()["recall"] > 0.95 and final.scores()["precision"] > 0.6
    assert final.fp / (final.fp + final.tn) < 0.02


def test_confirmed_static_surfaces_are_cut_out_of_the_growing():
    # the square slides along the top edge of the near band at the band's depth: one depth-connected region
    frames = _parallax_frames(square_z=1.0, square_y=70, band_top=90)
    scores = {}
    for cut in (False, True):
        # the tolerance covers the PnP error of this crafted scene (up to 3 cm along z over 5 frames)
        # (the trail seeds off: they reach the band where this pose error spoils its colour check, precision 0.49 with them)
        d = LKViBeRGBDDetector({"process_scale": 1.0, "grow_cut_static": cut, "static_abs_m": 0.05, "grow_left": False})
        counts = MaskCounts()
        for i, (img, depth, gt, intr) in enumerate(frames):
            m = d.detect(img, depth, intr)
            if i >= 15:
                counts.add(m, gt)
        scores[cut] = counts.scores()
    assert scores[False]["precision"] < 0.4  # the band comes with the square ...
    # ... unless the past frame confirms it static (the 5 px rim dilation caps this small square's precision near 0.6)
    assert scores[True]["precision"] > 0.55 and scores[True]["recall"] > 0.9


# -- the compiled kernels against plain numpy ------------------------------------------------


def test_classify_kernel_matches_the_numpy_definition():
    from semslam_plugins.lk_vibe import kernels

    rng = np.random.default_rng(3)
    C, N, H, W = 3, 20, 17, 23
    img = rng.integers(0, 256, (C, H, W), dtype=np.uint8)
    samples = np.clip(img[:, None].astype(int) + rng.integers(-40, 41, (C, N, H, W)), 0, 255).astype(np.uint8)
    thr = rng.integers(1, 256, (H, W), dtype=np.uint8)
    valid = rng.random((H, W)) > 0.2
    unit = rng.random((C, H, W)).astype(np.float32)
    unit /= np.linalg.norm(unit, axis=0)
    homogeneous = rng.random((H, W)) > 0.5
    dmax2 = 400.0
    out = np.empty((H, W), bool)
    kernels.classify(samples, img, thr, 2, valid, unit, homogeneous, dmax2, out)
    dist = np.abs(samples.astype(int) - img[:, None].astype(int)).sum(axis=0)  # (N, H, W) L1 over channels
    bg = (dist < thr[None].astype(int)).sum(axis=0) >= 2
    x = img.astype(np.float64)
    xu = (x * unit).sum(axis=0)
    distorted = ((x * x).sum(axis=0) - xu * xu > dmax2) & homogeneous
    expected = ~(bg & ~distorted) & valid
    assert 0.2 < expected.mean() < 0.8  # both verdicts occur
    np.testing.assert_array_equal(out, expected)
    kernels.classify(samples, img, thr, 2, np.zeros((0, 0), bool), np.zeros((0, 0, 0), np.float32), homogeneous, dmax2, out)
    np.testing.assert_array_equal(out, ~bg)


def test_update_and_gather_kernels_match_fancy_indexing():
    from semslam_plugins.lk_vibe import kernels

    rng = np.random.default_rng(4)
    C, NHW, HW = 3, 60, 15
    model = rng.integers(0, 256, (C, NHW), dtype=np.uint8)
    img = rng.integers(0, 256, (C, HW), dtype=np.uint8)
    allowed = rng.random(HW) > 0.3
    inhibit = rng.random(HW) > 0.7
    pix = rng.choice(HW, 10, replace=False)
    pos = rng.choice(NHW, 10, replace=False)
    expected = model.copy()
    keep = allowed[pix] & ~inhibit[pix]
    expected[:, pos[keep]] = img[:, pix[keep]]
    kernels.update(model, img, allowed, pix, pos, inhibit)
    np.testing.assert_array_equal(model, expected)
    idx = rng.integers(0, NHW, 40)
    out = np.empty((C, 40), np.uint8)
    kernels.gather_columns(model, idx, out)
    np.testing.assert_array_equal(out, model[:, idx])


def test_depth_change_kernel_flags_points_the_past_frame_saw_behind():
    from semslam_plugins.lk_vibe import kernels

    H, W = 30, 40
    K = np.array([[40.0, 0, 20], [0, 40.0, 15], [0, 0, 1]])
    z = np.full((H, W), 3.0, np.float32)
    z[10:20, 10:20] = 1.0  # a box that moved in
    z[0, 0] = 0.0  # invalid depth
    past = np.full((H, W), 3.0, np.float32)  # the past frame saw the wall everywhere
    out, confirmed, same = np.empty((H, W), bool), np.empty((H, W), bool), np.empty((H, W), bool)
    t = np.array([0.1, 0.0, 0.0])  # the camera moved 10 cm along x
    none = np.zeros((0, 0, 3), np.uint8)  # no colour test
    kernels.depth_change(z, past, past, none, none, K, np.eye(3), t, 0.05, 0.03, 0.02, 0.01, 40.0, out, confirmed, same)
    assert out[10:20, 10:20].all() and not same.any()
    assert not out[z > 2].any()
    # the wall is confirmed where the past frame saw it, and where its reprojection leaves the
    # past image (x - 40 * 0.1 / 3 < -0.5 for x = 0: not seen, no evidence either way)
    assert confirmed[z > 2].all() and not confirmed[10:20, 10:20].any() and not confirmed[0, 0]
    past[:] = 0.5  # something nearer hid everything in the past: no evidence
    kernels.depth_change(z, past, past, none, none, K, np.eye(3), t, 0.05, 0.03, 0.02, 0.01, 40.0, out, confirmed, same)
    assert not out.any() and not confirmed[:, 1:].any() and confirmed[1:, 0].all()  # column 0 leaves the past view


def test_continuity_kernel_matches_the_numpy_definition():
    from semslam_plugins.lk_vibe import kernels

    rng = np.random.default_rng(5)
    z = rng.uniform(1.0, 1.2, (13, 17)).astype(np.float32)
    z[rng.random(z.shape) < 0.1] = 0.0
    out = np.empty(z.shape, bool)
    kernels.continuity(z, np.zeros((0, 0), bool), 0.02, 0.1, out)

    def definition(z):
        thr = 0.02 + 0.1 * z
        m = z > 0
        m[:, :-1] &= np.abs(z[:, 1:] - z[:, :-1]) <= thr[:, :-1]
        m[:-1, :] &= np.abs(z[1:, :] - z[:-1, :]) <= thr[:-1, :]
        return m

    m = definition(z)
    assert 0.2 < m.mean() < 0.9
    np.testing.assert_array_equal(out, m)
    # cut pixels count as pixels without depth, the depth itself untouched
    cut = rng.random(z.shape) < 0.2
    before = z.copy()
    kernels.continuity(z, cut, 0.02, 0.1, out)
    np.testing.assert_array_equal(out, definition(np.where(cut, np.float32(0), z)))
    assert not out[cut].any() and np.array_equal(z, before)


def test_rgbd_takes_its_tracks_and_pose_from_the_mask_blind_motion():
    """With the pipeline's mask-blind motion (``ctx.motion``) lk_vibe_rgbd tracks nothing
    itself: its tracks, their verdicts and its rigid motion are the motion's; without one (or
    on a frame whose motion is unknown) it tracks on its own."""
    from semslam.motion import MotionOptions, MotionTracker

    frames = _parallax_frames(n=24)
    tracker = MotionTracker(MotionOptions(scale=0.5))
    shared, own = LKViBeRGBDDetector({"process_scale": 1.0}), LKViBeRGBDDetector({"process_scale": 1.0, "shared_motion": False})
    counts = {"shared": MaskCounts(), "own": MaskCounts()}
    used = 0
    for i, (img, depth, gt, intr) in enumerate(frames):
        m = tracker.track(i, img, depth, intr, np.eye(4))
        masks = {"shared": shared.detect(img, depth, intr, m), "own": own.detect(img, depth, intr, m)}
        if i >= 4:
            for k, mask in masks.items():
                counts[k].add(mask, gt)
        if i == 0 or not m.ok:
            continue
        used += 1
        gm = shared.last["motion"]
        np.testing.assert_allclose(gm.p1, m.uv * 2.0, atol=1e-4)  # motion px (0.5) -> detector px (1.0)
        np.testing.assert_array_equal(gm.moving, m.state == -1)
        np.testing.assert_allclose(gm.rigid[1], np.linalg.inv(m.T_prev_cur)[:3, 3], atol=1e-9)
        assert shared._prev_corners is None  # no corners of its own were detected
        assert len(own.last["motion"].p1) != len(gm.p1) or not np.allclose(own.last["motion"].p1, gm.p1)
        if shared.last["status"] == "depth":  # the mask grown in depth: no homography was fitted for it ...
            assert gm.ok and gm.H is None and gm.fit is not None
        H = gm.homography()  # ... until one is asked for: the fit to the tracks on the camera motion
        want, _ = cv2.findHomography(gm.p0[gm.inlier], gm.p1[gm.inlier], cv2.RANSAC, shared.cfg.motion.ransac_px, maxIters=200, confidence=0.99)
        np.testing.assert_array_equal(H, want)
        assert gm.fit is None and gm.residual.shape == (len(gm.p0),) and np.median(gm.residual[gm.inlier]) < 1.0
    assert used >= 20
    assert counts["shared"].scores()["f1"] > 0.5 and counts["own"].scores()["f1"] > 0.5  # the square, found either way
    # the motion unknown for a frame: the detector's own LK + PnP for it
    img, depth, _, intr = frames[-1]  # the last frame again: the detector's own tracks find no motion
    lost = tracker.track(99, img, depth, intr, np.eye(4))
    lost.ok = False
    shared.detect(img, depth, intr, lost)
    gm = shared.last["motion"]
    assert gm.ok and gm.corners > len(lost.uv) and gm.median_flow < 0.1


def test_rgbd_at_the_motions_size_takes_its_resized_frame():
    """At the mask-blind motion's processing size, lk_vibe_rgbd takes the motion's resized
    colour frame (the same pixels) instead of resizing the frame again: the masks are the same."""
    from semslam.motion import MotionOptions, MotionTracker

    frames = _parallax_frames(n=12)
    tracker = MotionTracker(MotionOptions(scale=0.5))
    shared, resized = LKViBeRGBDDetector({"process_scale": 0.5}), LKViBeRGBDDetector({"process_scale": 0.5})
    for i, (img, depth, _, intr) in enumerate(frames):
        m = tracker.track(i, img, depth, intr, np.eye(4))
        assert m.image.shape == (img.shape[0] // 2, img.shape[1] // 2, 3) and not m.image.flags.writeable
        np.testing.assert_array_equal(m.image, cv2.resize(img, m.image.shape[1::-1], interpolation=cv2.INTER_AREA))
        small = m.image
        a = shared.detect(img, depth, intr, m)
        m.image = None  # the detector resizes the frame itself
        np.testing.assert_array_equal(a, resized.detect(img, depth, intr, m))
        assert shared.last["img"] is small and resized.last["img"] is not small


def test_rgbd_widens_its_left_window_with_the_motions_noise():
    """The shared motion's noise scale (CameraMotion.noise_scale) widens the depth window of the
    test for surfaces that left to the nearest odd size (5 -> 11 at 2.0, 7 at 1.3), never below
    ``change_window``; the test for depth that moved in keeps ``change_window``; without
    ``left_window_noise`` both keep it."""
    from semslam.motion import MotionOptions, MotionTracker

    d = LKViBeRGBDDetector({"process_scale": 0.5})
    assert [d._noise_window(s) for s in (0.5, 1.0, 1.3, 2.0)] == [5, 5, 7, 11]
    frames = _parallax_frames(n=8)
    for widen in (True, False):
        tracker = MotionTracker(MotionOptions(scale=0.5))
        det = LKViBeRGBDDetector({"process_scale": 0.5, "left_window_noise": widen})
        for i, (img, depth, _, intr) in enumerate(frames):
            m = tracker.track(i, img, depth, intr, np.eye(4))
            m.noise_scale = 2.0
            det.detect(img, depth, intr, m)
        assert det._left_window == (11 if widen else 5)
        assert {w for _, _, w in det._zmins} == ({5, 11} if widen else {5})


def _exit_frames(n: int = 14):
    """A camera translating sideways over a textured wall at 4 m; a 40 px square at 2 m slides
    out of the view at the right border (cut by it from the first frame): its leading edge is
    never in view, so its depth never moves in anywhere."""
    import cv2

    h, w, f, tx = 120, 160, 200.0, 0.012
    far = texture(h, w + 200, seed=21)
    obj = texture(40, 40, seed=23, blur=0.6)[..., ::-1]
    intr = Intrinsics(f, f, (w - 1) / 2, (h - 1) / 2, w, h)
    frames = []
    for i in range(n):
        sx = 20 + f * tx * i / 4.0
        img = cv2.warpAffine(far, np.float32([[1, 0, -sx], [0, 1, 0]]), (w, h), flags=cv2.INTER_LINEAR)
        depth = np.full((h, w), 4.0, np.float32)
        gt = np.zeros((h, w), bool)
        ox, oy = 126 + 2 * i, 40
        vis = slice(ox, min(ox + 40, w))
        img[oy : oy + 40, vis] = obj[:, : vis.stop - vis.start]
        depth[oy : oy + 40, vis] = 2.0
        gt[oy : oy + 40, vis] = True
        frames.append((img, depth, gt, intr))
    return frames


def test_a_mover_leaving_the_view_is_found_beside_the_place_it_left():
    # nothing moves in on a square leaving the view at the border; where its past surface is
    # seen beyond now (its trail) the square stands beside it at that depth, and its region grows
    recall, left = {}, None
    for on in (False, True):
        d = LKViBeRGBDDetector({"process_scale": 1.0, "grow_left": on})
        counts, seeds = MaskCounts(), MaskCounts()
        for i, (img, depth, gt, intr) in enumerate(_exit_frames()):
            m = d.detect(img, depth, intr)
            if i >= 6:
                counts.add(m, gt)
                if on:
                    seeds.add(d.last["left"], gt)
                    assert not d.last["depth_new"][gt].any()  # no leading edge in view
        recall[on] = counts.scores()["recall"]
        if on:
            left = seeds.scores()
    assert left["precision"] > 0.9 and left["recall"] > 0.02  # the seeds lie on the square
    assert recall[True] > 0.8 and recall[True] > recall[False] + 0.3, recall


def test_depth_change_kernel_s_colour_test_matches_the_numpy_definition():
    from semslam_plugins.lk_vibe import kernels

    rng = np.random.default_rng(4)
    h, w, f = 30, 40, 50.0
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    z = rng.uniform(1.0, 3.0, (h, w)).astype(np.float32)
    z[rng.random((h, w)) < 0.1] = 0
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([xx * 6, yy * 8, np.full((h, w), 100)], -1).astype(np.uint8)  # neighbours alike, far pixels not
    past = img.copy()
    past[rng.random((h, w)) < 0.3] = 0
    c, s = np.cos(0.02), np.sin(0.02)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    t = np.array([0.03, -0.01, 0.02])
    moved, confirmed, out = np.empty((h, w), bool), np.empty((h, w), bool), np.empty((h, w), bool)
    kernels.depth_change(z, z, z, img, past, K, np.ascontiguousarray(R.T), R.T @ t, 0.05, 0.03, 0.02, 0.01, 40.0, moved, confirmed, out)
    want = np.zeros((h, w), bool)
    for y in range(h):
        for x in range(w):
            if z[y, x] > 0:
                X = z[y, x] * np.array([(x - K[0, 2]) / f, (y - K[1, 2]) / f, 1.0])
                P = R.T @ (X - t)
                if P[2] > 0:
                    u, v = int(f * P[0] / P[2] + K[0, 2] + 0.5), int(f * P[1] / P[2] + K[1, 2] + 0.5)
                    fu, fv = f * P[0] / P[2] + K[0, 2] + 0.5, f * P[1] / P[2] + K[1, 2] + 0.5
                    if 0 <= fu < w and 0 <= fv < h:
                        want[y, x] = np.abs(img[y, x].astype(int) - past[v, u].astype(int)).sum() < 40
    np.testing.assert_array_equal(out, want)
    assert 0 < want.sum() < want.size
