"""The mask guard (semslam.guard) and the mask-blind camera motion (semslam.motion) on small
crafted scenes: a textured wall, a floor and a flat panel in front of them, rendered exactly
(colour and depth) for a camera that translates sideways."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from semslam.config import GuardOptions, RunConfig
from semslam.guard import COUNTERS, MaskGuard, depth_segments
from semslam.motion import MotionOptions, MotionTracker, aperture_weights, kabsch, lift, project
from semslam.types import Frame, Intrinsics

W, H = 320, 240
K = Intrinsics(250.0, 250.0, 159.5, 119.5, W, H, 5000.0, "test")
WALL_Z = 3.0
PANEL_Z = 1.5


def _texture(seed: int, size: int = 1024) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = rng.integers(0, 256, (size // 8, size // 8, 3), dtype=np.uint8)
    t = cv2.resize(t, (size, size), interpolation=cv2.INTER_CUBIC)
    fine = rng.integers(0, 60, (size, size, 3), dtype=np.uint8)
    return cv2.add(cv2.GaussianBlur(t, (0, 0), 2.0), fine)


WALL_TEX, PANEL_TEX = _texture(1), _texture(2)


def render(cam_x: float, panel_x: float | None, panel_w: float = 0.6, panel_h: float = 0.8, index: int = 0, panel_tex: np.ndarray = PANEL_TEX) -> Frame:
    """The wall at WALL_Z and (when ``panel_x`` is given) a panel of panel_w x panel_h metres at
    PANEL_Z whose left edge is at world x ``panel_x``; the camera at (cam_x, 0, 0) looking along +z."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    rx, ry = (u - K.cx) / K.fx, (v - K.cy) / K.fy
    depth = np.full((H, W), WALL_Z, np.float32)
    # the wall's texture is fixed to the world: 200 texels per metre
    mx, my = (rx * WALL_Z + cam_x) * 200 + 512, ry * WALL_Z * 200 + 512
    rgb = cv2.remap(WALL_TEX, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    gt = np.zeros((H, W), bool)
    if panel_x is not None:
        X, Y = rx * PANEL_Z + cam_x, ry * PANEL_Z
        gt = (X >= panel_x) & (X < panel_x + panel_w) & (np.abs(Y) < panel_h / 2)
        px, py = (X - panel_x) * 400 + 100, Y * 400 + 512  # the panel's texture moves with it
        prgb = cv2.remap(panel_tex, px.astype(np.float32), py.astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        rgb[gt] = prgb[gt]
        depth[gt] = PANEL_Z
    pose = np.eye(4)
    pose[0, 3] = cam_x
    return Frame(index, index / 30.0, np.ascontiguousarray(rgb), depth, K, gt_pose=pose, gt_dynamic=gt)


def sequence(n: int, cam_step: float = 0.01, panel_step: float = 0.02, pause_from: int | None = None, panel_tex: np.ndarray = PANEL_TEX) -> list[Frame]:
    frames = []
    x = -0.6
    for i in range(n):
        moving = pause_from is None or i < pause_from
        frames.append(render(i * cam_step, x, index=i, panel_tex=panel_tex))
        if moving:
            x += panel_step
    return frames


def leading_edge(frame: Frame, width_px: int = 6) -> np.ndarray:
    """What a colour-change detector sees of a flat mover sliding right: a strip at its leading edge."""
    gt = frame.gt_dynamic
    cols = np.flatnonzero(gt.any(0))
    mask = np.zeros_like(gt)
    if len(cols):
        mask[:, cols[-1] - width_px + 1 : cols[-1] + 1] = gt[:, cols[-1] - width_px + 1 : cols[-1] + 1]
    return mask


def f1(mask: np.ndarray, gt: np.ndarray) -> float:
    tp = float((mask & gt).sum())
    return 2 * tp / max(float(mask.sum() + gt.sum()), 1.0)


# -- the motion ---------------------------------------------------------------------------------


def test_a_change_of_frame_size_restarts_the_tracks():
    tr = MotionTracker()
    for f in sequence(3):
        tr.track(f.index, f.rgb, f.depth, f.intrinsics, f.gt_pose)
    small = render(0.03, -0.54, index=3)
    rgb, depth = cv2.resize(small.rgb, (W // 2, H // 2)), cv2.resize(small.depth, (W // 2, H // 2), interpolation=cv2.INTER_NEAREST)
    m = tr.track(3, rgb, depth, K.scaled(W // 2, H // 2), small.gt_pose)
    assert not m.ok and m.tracked == 0 and tr.size == (W // 4, H // 4)
    np.testing.assert_allclose(m.pose[:3, 3], tr.pose[:3, 3])


def test_kabsch_recovers_a_rigid_transform():
    rng = np.random.default_rng(0)
    Q = rng.normal(size=(30, 3))
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))[0]
    T[:3, 3] = [0.3, -0.1, 0.2]
    P = Q @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(kabsch(P, Q), T, atol=1e-9)


def test_motion_follows_the_camera_and_flags_the_mover_tracks():
    frames = sequence(12)
    tr = MotionTracker()
    errs, moving_on_panel, static_on_panel = [], 0, 0
    for f in frames:
        m = tr.track(f.index, f.rgb, f.depth, f.intrinsics, f.gt_pose)
        if f.index >= 2:
            assert m.ok
            errs.append(abs(m.T_prev_cur[0, 3] - 0.01))  # X_prev = T X_cur: the camera moved +1 cm in x
            gt_small = cv2.resize(f.gt_dynamic.astype(np.uint8), tr.size, interpolation=cv2.INTER_NEAREST) > 0
            on = gt_small[np.clip(np.rint(m.uv[:, 1]).astype(int), 0, tr.size[1] - 1), np.clip(np.rint(m.uv[:, 0]).astype(int), 0, tr.size[0] - 1)]
            moving_on_panel += int((m.state[on] == -1).sum())
            static_on_panel += int((m.state[on] == 1).sum())
    assert np.median(errs) < 4e-3  # the wall carries the estimate, not the panel (which would bias it by ~1 cm)
    assert moving_on_panel > 10 * max(static_on_panel, 1)
    assert abs(tr.pose[0, 3] - frames[-1].gt_pose[0, 3]) < 0.02


def _near_far_tracks(frames: int = 1):
    """Tracks on a static surface 0.6 m away (the left half of the image, top), a mover at the
    same depth (left half, bottom) and a static wall at 3 m (right half); the depth image of
    the scene; and where the tracks are after the camera moved 1 cm sideways a frame and the
    mover 1.5 cm, ``frames`` frames later, with the camera motion over them estimated 4 mm off
    (within the mask-blind motion's frame-to-frame error on real frames)."""

    def grid(u0, u1, v0, v1):
        return np.stack(np.meshgrid(np.linspace(u0, u1, 6), np.linspace(v0, v1, 4)), -1).reshape(-1, 2)

    uv0 = np.concatenate([grid(20, 140, 20, 100), grid(20, 140, 140, 220), grid(180, 300, 20, 220)])
    near, mover, far = np.repeat(np.arange(3), 24)[None] == np.arange(3)[:, None]
    depth = np.where(np.arange(W)[None, :] < W // 2, 0.6, WALL_Z) * np.ones((H, 1))
    X0 = lift(uv0, depth, K, 0.1, 8.0)[0]
    X1 = X0 - [0.01 * frames, 0.0, 0.0]  # X_cur = X_prev - t
    X1[mover] += [0.015 * frames, 0.0, 0.0]
    u, v, _ = project(X1, K)
    T_est = np.eye(4)
    T_est[0, 3] = 0.01 * frames + 0.004
    return uv0, depth.astype(np.float32), X0, X1, np.stack([u, v], 1), T_est, near, far, mover


def test_the_tracks_verdict_allows_for_the_motions_own_error_at_their_depth():
    _, _, X0, X1, uv1, T_est, near, far, mover = _near_far_tracks()
    ok = np.ones(len(X0), bool)
    tr = MotionTracker(MotionOptions(inlier_drift_m=0.002))
    tr.K = K
    strict = tr._inliers_batch(T_est[None], X0, X1, ok, ok, uv1)[0]
    allowed = tr._inliers_batch(T_est[None], X0, X1, ok, ok, uv1, tr.opt.inlier_drift_m)[0]
    # 4 mm of error moves a point 0.6 m away by 1.7 px, one at 3 m by 0.3: without the allowance
    # the near static surface is off the camera motion, as the mover is
    assert strict[far].all() and not strict[near].any() and not strict[mover].any()
    assert allowed[far].all() and allowed[near].all() and not allowed[mover].any()


def test_the_baseline_test_allows_for_the_chained_motions_drift_at_their_depth():
    uv0, depth, _, _, uv3, T_est, near, far, mover = _near_far_tracks(frames=3)
    for drift in (0.0, 0.002):
        tr = MotionTracker(MotionOptions(baseline_drift_m=drift))
        tr.K = K
        tr._past = [(depth, np.eye(4))] * 3  # [k]: k + 1 frames back; the tracks were last seen 3 back
        hist = np.full((len(uv0), 5, 2), np.nan, np.float32)
        hist[:, 2] = uv0
        flagged = tr._baseline_outliers(uv3, hist, depth, T_est)  # the chained pose: 3 cm and 4 mm
        assert flagged[mover].all() and not flagged[far].any()
        # without the allowance the 4 mm flag the near static surface (1.7 px against 1.5)
        assert flagged[near].all() if drift == 0 else not flagged[near].any()


def _stripes(angle_deg: float, period: float = 6.0) -> np.ndarray:
    """A grey image of straight stripes running at ``angle_deg`` from the image's x axis."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    a = np.deg2rad(angle_deg)
    across = -u * np.sin(a) + v * np.cos(a)  # the coordinate across the stripes
    return np.clip(128 + 90 * np.sin(2 * np.pi * across / period), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("angle", [90.0, 0.0, 30.0])
def test_the_aperture_form_measures_a_stripes_error_across_it_only(angle):
    grey = _stripes(angle)
    uv = np.array([[100.0, 80.0], [200.0, 160.0]], np.float32)
    ap = aperture_weights(grey, uv, 11)
    a = np.deg2rad(angle)
    along, across = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])

    def err2(d):
        return ap[:, 0] * d[0] ** 2 + 2 * ap[:, 1] * d[0] * d[1] + ap[:, 2] * d[1] ** 2

    assert np.allclose(err2(3 * across), 9.0, atol=0.05)  # across the stripes: the plain distance
    assert (err2(3 * along) < 0.05).all()  # along them: the window cannot tell
    # a textured window (two gradient directions) keeps most of the distance in every direction
    tex = cv2.cvtColor(WALL_TEX[:H, :W], cv2.COLOR_RGB2GRAY)
    ap = aperture_weights(tex, uv, 11)
    for d in (3 * along, 3 * across):
        e = ap[:, 0] * d[0] ** 2 + 2 * ap[:, 1] * d[0] * d[1] + ap[:, 2] * d[1] ** 2
        assert (e > 0.25 * 9).all() and (e <= 9.0 + 1e-3).all()
    # no texture at all: the plain distance
    flat = aperture_weights(np.full((H, W), 90, np.uint8), uv, 11)
    assert np.allclose(flat, [1.0, 0.0, 1.0])


def test_the_aperture_form_changes_only_the_verdicts_shown_never_the_motion():
    """The motion, the tracks' ages and their history are the same with the aperture form and
    without; a verdict it changes goes from off the camera motion (-1) to unknown (0)."""
    frames = sequence(12)
    runs = []
    for aperture in (True, False):
        tr = MotionTracker(MotionOptions(aperture=aperture))
        runs.append([tr.track(f.index, f.rgb, f.depth, f.intrinsics, f.gt_pose) for f in frames])
    for a, b in zip(*runs):
        assert np.array_equal(a.pose, b.pose) and np.array_equal(a.static_age, b.static_age) and np.array_equal(a.moved_recently, b.moved_recently)
        assert np.all((a.state == b.state) | ((b.state == -1) & (a.state == 0)))


def test_a_track_that_slid_along_its_stripe_is_not_taken_off_the_camera_motion():
    """A static camera and a wall of horizontal stripes: LK cannot pin a track's position along a
    stripe, so a track 3 px along its stripe from where the motion puts it is on the camera motion
    (off it without the aperture form); 3 px across the stripes it is off either way."""
    grey = _stripes(0.0)
    depth = np.full((H, W), WALL_Z, np.float32)
    uv0 = np.array([[60.0, 60.0], [160.0, 120.0], [260.0, 180.0]], np.float32)
    slid, crossed = uv0 + [3.0, 0.0], uv0 + [0.0, 3.0]
    for aperture in (True, False):
        tr = MotionTracker(MotionOptions(aperture=aperture))
        tr.K = K
        tr._past = [(depth, np.eye(4))] * 3
        hist = np.full((3, 5, 2), np.nan, np.float32)
        hist[:, 2] = uv0
        for uv, off in ((slid, not aperture), (crossed, True)):
            ap = aperture_weights(grey, uv, tr.opt.win_size) if aperture else None
            assert (tr._baseline_outliers(uv, hist, depth, np.eye(4), ap) == off).all()
            X0 = lift(uv0, depth, K, 0.1, 8.0)[0]
            ok = np.ones(3, bool)
            on = tr._inliers_batch(np.eye(4)[None], X0, X0, ok, ok, uv, 0.0, ap)[0]
            assert (on != off).all()  # the frame-to-frame verdict the same way


def test_the_noise_tolerance_changes_only_the_verdicts_shown_never_the_motion():
    """The motion, the tracks' ages and their history are the same whatever ``noise_ref_px``; a
    verdict the noise's tolerance changes goes from off the camera motion (-1) to unknown (0)."""
    frames = sequence(12)
    runs = []
    for ref in (0.01, 0.0):  # 0.01 px: half this scene's noise (about 0.02 px), the tolerances doubled
        tr = MotionTracker(MotionOptions(noise_ref_px=ref))
        runs.append([tr.track(f.index, f.rgb, f.depth, f.intrinsics, f.gt_pose) for f in frames])
    changed = 0
    for a, b in zip(*runs):
        assert np.array_equal(a.pose, b.pose) and np.array_equal(a.static_age, b.static_age) and np.array_equal(a.moved_recently, b.moved_recently)
        assert np.all((a.state == b.state) | ((b.state == -1) & (a.state == 0)))
        assert b.noise_scale == 1.0 and (a.noise_scale > 1.0) == a.ok
        changed += int(((b.state == -1) & (a.state == 0)).sum())
        assert a.info.get("noise_unknown", 0) == int(((b.state == -1) & (a.state == 0)).sum())
    assert changed > 0
    # the sliding panel's tracks stay off the motion over the baseline (5 frames), beyond the doubled tolerance
    assert all((a.state == -1).sum() >= 30 for a in runs[0][3:])


def _real_frames(folder, stride: int, n: int):
    from semslam.pipeline import open_source
    from semslam.registry import Registry, get_plugin_manager

    cfg = RunConfig(source=str(folder))
    src = open_source(str(folder), Registry(get_plugin_manager(cfg.plugins)), cfg)
    return [src.frame(i) for i in range(0, min(len(src), n * stride), stride)]


def test_the_noise_scale_follows_the_sensor_and_the_camera_speed(seven_scenes):
    """The fit's noise, over ``noise_ref_px``: 1 in a synthetic room (colour and depth agree), above
    1 on 7-Scenes, whose colour and depth do not quite agree, and higher at every second frame (the
    camera twice as fast) than at every frame."""

    def scales(frames):
        tr = MotionTracker(MotionOptions(noise_ref_px=0.13))
        return np.array([tr.track(f.index, f.rgb, f.depth, f.intrinsics, f.gt_pose).noise_scale for f in frames])

    assert (scales(sequence(12, panel_step=0.0)) == 1.0).all()
    frames = _real_frames(seven_scenes, 1, 100)
    slow, fast = scales(frames), scales(frames[::2])
    assert np.median(fast) > 1.2 * np.median(slow) and fast.max() > 1.5, (np.median(slow), np.median(fast))
    assert (slow[:20] < 1.3).all()  # the first frames, at 0.3° a frame and less: about the level the tolerances were chosen at


def test_a_faster_camera_on_a_static_room_raises_few_false_alarms(seven_scenes):
    """Every second 7-Scenes frame (the camera at about 0.6° a frame, a static room): the default
    detector and the guard mask a fraction of what they mask with the plain tolerances (the
    tracks' and the depth window of lk_vibe_rgbd's test for surfaces that left), which take the
    room's clutter for movers."""
    from semslam.registry import Registry, get_plugin_manager

    frames = _real_frames(seven_scenes, 2, 40)
    masked = {}
    for ref in (0.13, 0.0):
        cfg = RunConfig(source=str(seven_scenes), guard={"noise_ref_px": ref})
        det = Registry(get_plugin_manager(cfg.plugins)).create("detector", "lk_vibe_rgbd", cfg.component_options("lk_vibe_rgbd"))
        guard = MaskGuard(cfg.guard)
        px = []
        for f in frames:
            m = guard.observe(f, f.gt_pose)
            px.append(int(guard.check(f, det.detect(f.rgb, f.depth, f.intrinsics, m), m).mask.sum()))
        masked[ref] = np.mean(px[5:])
    assert masked[0.13] < 0.4 * masked[0.0], masked


# -- the guard ----------------------------------------------------------------------------------


def _run_guard(frames, proposals, semantic=None, segmented=False, **options):
    guard = MaskGuard(GuardOptions(**options))
    out = []
    for i, (f, p) in enumerate(zip(frames, proposals)):
        motion = guard.observe(f, f.gt_pose)
        out.append(guard.check(f, p, motion, semantic=None if semantic is None else semantic[i], segmented=segmented))
    return out


def test_depth_segments_split_at_depth_steps():
    f = render(0.0, -0.3)
    labels, areas = depth_segments(f.depth, f.depth > 0, 0.03, 0.03)
    panel = np.unique(labels[f.gt_dynamic])
    panel = panel[panel > 0]  # 0: the discontinuity pixels themselves
    assert len(panel) == 1
    assert areas[panel[0]] == pytest.approx(f.gt_dynamic.sum(), rel=0.05)  # the panel alone, the wall apart
    assert labels[0, 0] != panel[0]


def test_a_sliding_panel_is_masked_whole_not_along_its_edge():
    frames = sequence(14)
    props = [leading_edge(f) for f in frames]
    decisions = _run_guard(frames, props)
    later = range(4, len(frames))
    before = np.mean([f1(props[i], frames[i].gt_dynamic) for i in later])
    after = np.mean([f1(decisions[i].mask, frames[i].gt_dynamic) for i in later])
    assert before < 0.35 and after > 0.9
    assert sum(d.counts["filled"] for d in decisions) >= len(later)
    assert all(d.added is not None and d.added.any() for d in decisions[4:])


def edges(frame: Frame, width_px: int = 12) -> np.ndarray:
    """What a depth-change detector sees of a flat mover sliding sideways: strips at both
    edges (its interior lies where its own surface was a frame earlier)."""
    gt = frame.gt_dynamic
    cols = np.flatnonzero(gt.any(0))
    mask = np.zeros_like(gt)
    if len(cols):
        for a in (cols[0], cols[-1] - width_px + 1):
            mask[:, a : a + width_px] = gt[:, a : a + width_px]
    return mask


def test_a_filled_segment_stays_whole_while_its_edges_are_seen():
    # a plain (trackless) panel: no track evidence, so only the proposal speaks. The first frames
    # propose it whole, later ones only its two edges (about a quarter of it). (From frame 10 on
    # a wall track at the panel's leading edge stays on the wall and counts as static evidence
    # on the panel, which ends the hysteresis: the sequence stops before.)
    frames = sequence(10, panel_tex=np.full((1024, 1024, 3), 128, np.uint8))
    props = [f.gt_dynamic.copy() if i < 3 else edges(f) for i, f in enumerate(frames)]
    later = range(4, len(frames))
    assert np.mean([f1(props[i], frames[i].gt_dynamic) for i in later]) < 0.5
    on = _run_guard(frames, props)
    assert min(f1(on[i].mask, frames[i].gt_dynamic) for i in later) > 0.9
    off = _run_guard(frames, props, continue_fill=False)
    assert max(f1(off[i].mask, frames[i].gt_dynamic) for i in later) < 0.5
    # the hysteresis needs the proposal: with it gone, only the memory's own rules apply
    gone = _run_guard(frames, [p if i < 3 else np.zeros_like(p) for i, p in enumerate(props)], memory=False)
    assert not any(gone[i].mask.any() for i in later)


def test_a_paused_mover_stays_masked_and_is_released_later():
    # the panel slides for 8 frames, then stands still; the proposal stops with it
    frames = sequence(30, pause_from=8)
    props = [leading_edge(f) if i < 8 else np.zeros((H, W), bool) for i, f in enumerate(frames)]
    decisions = _run_guard(frames, props, release_frames=12)
    held = [f1(decisions[i].mask, frames[i].gt_dynamic) for i in range(9, 19)]
    assert min(held) > 0.85  # memory keeps the mover masked while it pauses
    assert sum(d.counts["held"] for d in decisions[9:]) >= 8
    assert not decisions[-1].mask.any()  # ... and lets it go once it showed no motion for release_frames
    # with the tracks' allowance for the motion's error the paused panel's own rim tracks pass
    # for static; the carried mask's rim falls just outside the panel, so they end the hold at
    # once unless static evidence must lie beside_px beyond the carried mask
    # (without memory_pieces, which keeps carried pieces whose own tracks moved lately)
    allow = {"inlier_drift_m": 0.002, "baseline_drift_m": 0.002}
    rim = _run_guard(frames, props, release_frames=12, memory_pieces=False, **allow)
    assert min(f1(rim[i].mask, frames[i].gt_dynamic) for i in range(9, 19)) < 0.5
    beside = _run_guard(frames, props, release_frames=12, beside_px=1, memory_pieces=False, **allow)
    assert min(f1(beside[i].mask, frames[i].gt_dynamic) for i in range(9, 19)) > 0.85
    pieces = _run_guard(frames, props, release_frames=12, **allow)
    assert min(f1(pieces[i].mask, frames[i].gt_dynamic) for i in range(9, 19)) > 0.85
    # without memory the pause is lost once the tracks' 5-frame baseline no longer spans the motion
    plain = _run_guard(frames, props, memory=False)
    assert max(f1(plain[i].mask, frames[i].gt_dynamic) for i in range(15, 20)) < 0.05


def on_a_ledge(frame: Frame, cam_x: float, top: float = 0.4, height: float = 0.15, x: tuple[float, float] = (-0.8, 0.5)) -> Frame:
    """``frame`` with a static textured ledge at the panel's depth right below it (world y from
    ``top`` down ``height`` metres, world x within ``x``): depth joins the sliding panel to it."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    X, Y = (u - K.cx) / K.fx * PANEL_Z + cam_x, (v - K.cy) / K.fy * PANEL_Z
    ledge = (Y >= top) & (Y < top + height) & (X >= x[0]) & (X < x[1])
    tex = cv2.remap(WALL_TEX, (X * 300 + 512).astype(np.float32), (Y * 300 + 300).astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    frame.rgb[ledge] = tex[ledge]
    frame.depth[ledge] = PANEL_Z
    return frame


def test_the_memory_keeps_a_mover_the_detector_loses_while_it_moves_on():
    # the panel slides along a static ledge at its own depth (one depth segment, whose ledge holds
    # static tracks: never filled whole); the detector outlines the panel for 6 frames, then sees
    # only its leading edge, while the panel's tracks still move
    frames = [on_a_ledge(f, i * 0.01) for i, f in enumerate(sequence(16))]
    props = [f.gt_dynamic.copy() if i < 6 else leading_edge(f) for i, f in enumerate(frames)]
    later = range(8, len(frames))
    assert np.mean([f1(props[i], frames[i].gt_dynamic) for i in later]) < 0.3
    kept = _run_guard(frames, props)
    assert min(f1(kept[i].mask, frames[i].gt_dynamic) for i in later) > 0.7
    assert not any((kept[i].mask & ~frames[i].gt_dynamic & (frames[i].depth > PANEL_Z + 0.5)).sum() > 0.05 * frames[i].gt_dynamic.sum() for i in later)  # not its trail on the wall
    for off in ({"memory_out": False}, {"memory_depth": 0.0}, {"segmented": True}):  # either off, or a segmenter in the run: the carried mask goes, seen again
        lost = _run_guard(frames, props, **off)
        assert max(f1(lost[i].mask, frames[i].gt_dynamic) for i in later) < 0.4, off


def test_the_background_a_mover_uncovers_is_not_masked():
    # a fast panel (6 cm a frame) slides right over the wall; the detector claims the panel and the
    # strip of wall it left uncovered since the last frame (a depth-change detector sees both)
    frames = sequence(12, panel_step=0.06)
    trail = [np.zeros_like(frames[0].gt_dynamic)] + [p.gt_dynamic & ~f.gt_dynamic for p, f in zip(frames, frames[1:])]
    props = [f.gt_dynamic | t for f, t in zip(frames, trail)]
    later = range(3, len(frames))
    assert all(trail[i].sum() > 1000 for i in later)

    def kept(decisions):
        return [float((decisions[i].mask & trail[i]).sum()) / trail[i].sum() for i in later]

    off = _run_guard(frames, props, uncovered_gap_m=0.0)
    assert min(kept(off)) == 1.0 and not any(d.counts["uncovered"] for d in off)
    on = _run_guard(frames, props, uncovered_gap_m=0.08, uncovered_gap_rel=0.05)
    assert max(kept(on)) < 0.45 and all(on[i].counts["uncovered"] > 0 for i in later)  # the strip's guard pixels (4 px each) that lie wholly on the wall
    # with a segmenter in the run the rule is off (its fuser has a trail rule of its own)
    assert kept(_run_guard(frames, props, segmented=True)) == kept(_run_guard(frames, props, segmented=True, uncovered_gap_m=0.0))
    # the panel itself stays masked, every pixel of it
    assert min(f1(on[i].mask, frames[i].gt_dynamic) for i in later) >= min(f1(off[i].mask, frames[i].gt_dynamic) for i in later)
    assert all((on[i].mask & frames[i].gt_dynamic).sum() == (off[i].mask & frames[i].gt_dynamic).sum() for i in later)  # its trailing edge too, where a guard pixel holds both


def test_the_uncovered_pixels_at_full_size_are_those_at_the_guard_pixels_depth():
    from semslam import resize_nearest
    from semslam.guard import _at_depth

    rng = np.random.default_rng(0)
    for (h, w), (H, W) in (((120, 160), (480, 640)), ((100, 133), (480, 640))):
        small = np.zeros((h, w), bool)
        small[rng.integers(0, h, 30), rng.integers(0, w, 30)] = True
        small_depth = rng.uniform(0.5, 4, (h, w)).astype(np.float32)
        depth = resize_nearest(small_depth, (W, H)) + rng.normal(0, 0.05, (H, W)).astype(np.float32)
        d_up = resize_nearest(np.where(small, small_depth, np.float32(0)), (W, H))
        full = (d_up > 0) & (np.abs(depth - d_up) <= 0.03 + 0.03 * d_up)  # the whole frame upsampled
        assert 0 < full.sum() < (d_up > 0).sum()  # the noisy depth leaves some of each block out
        got = np.zeros(depth.shape, bool)
        got[_at_depth(small, small_depth, depth, 0.03, 0.03)] = True
        np.testing.assert_array_equal(got, full)


def test_a_piece_is_released_only_on_tracks_that_settled():
    # the panel slides along a static ledge at its own depth (never filled whole: its proposal is
    # judged piece by piece) for 8 frames, then stands; a detector claims it whole throughout.
    # Its tracks pass for static a few frames after it stops, long before it is known to stay; a
    # claim on a panel that never moved goes at once either way
    frames = [on_a_ledge(f, i * 0.01) for i, f in enumerate(sequence(24, pause_from=8))]
    props = [f.gt_dynamic.copy() for f in frames]
    # (the release itself, without memory_pieces, which would keep the carried panel either way)
    quick = _run_guard(frames, props, release_quiet=0, memory_pieces=False)
    settled = _run_guard(frames, props, release_quiet=10, memory_pieces=False)
    assert min(f1(settled[i].mask, frames[i].gt_dynamic) for i in range(14, 21)) > 0.9
    assert max(f1(quick[i].mask, frames[i].gt_dynamic) for i in range(14, 21)) < 0.1
    assert sum(d.counts["released"] for d in quick[14:21]) >= 7 and sum(d.counts["released"] for d in settled[:21]) == 0
    assert not settled[-1].mask.any()  # ... and released once its tracks kept still for release_quiet frames
    still = [on_a_ledge(f, i * 0.01) for i, f in enumerate(sequence(12, panel_step=0.0))]
    for d in _run_guard(still, [f.gt_dynamic.copy() for f in still], release_quiet=10, memory_pieces=False)[2:]:
        assert not d.mask.any()


def test_a_mover_that_stops_beside_static_evidence_on_its_segment_stays_masked():
    """The panel slides along a static ledge at its own depth for 8 frames, claimed whole, then
    stands and nothing claims it. Its segment holds the ledge's static tracks, so it is never held
    whole: without ``memory_pieces`` (on by default) the mask goes a few frames after it stops, with
    it the carried panel stays (its own tracks moved lately). A claim on a panel that never moved is
    not kept."""
    frames = [on_a_ledge(f, i * 0.01) for i, f in enumerate(sequence(24, pause_from=8))]
    props = [f.gt_dynamic.copy() if i < 8 else np.zeros((H, W), bool) for i, f in enumerate(frames)]
    off = _run_guard(frames, props, memory_pieces=False)
    on = _run_guard(frames, props)
    after = range(15, len(frames))
    assert max(f1(off[i].mask, frames[i].gt_dynamic) for i in after) < 0.05
    assert min(f1(on[i].mask, frames[i].gt_dynamic) for i in after) > 0.7
    assert all(on[i].counts["stopped"] >= 1 for i in after) and not any(d.counts["stopped"] for d in off)
    still = [on_a_ledge(f, i * 0.01) for i, f in enumerate(sequence(24, panel_step=0.0))]
    claims = [f.gt_dynamic.copy() if i < 8 else np.zeros((H, W), bool) for i, f in enumerate(still)]
    for d in _run_guard(still, claims)[8:]:
        assert not d.mask.any()


PLAIN = np.full((1024, 1024, 3), 128, np.uint8)  # a plain grey panel: no corner, no LK track on it


def test_the_dense_check_releases_a_plain_static_object_a_segmenter_took_for_a_mover():
    """A plain panel that stands still, proposed as dynamic in every frame by a segmenter alone
    (a chair taken for a person): no track on it can say it is static, but its depth, moved into the frames 3 and 6
    back, meets what they saw; with ``dense_release`` it is released from the eighth frame on
    (the first frame has no motion, so the sixth frame back is known from then)."""
    frames = sequence(14, panel_step=0.0, panel_tex=PLAIN)
    props = [f.gt_dynamic.copy() for f in frames]
    plain = _run_guard(frames, props)
    assert sum(f1(d.mask, f.gt_dynamic) > 0.9 for d, f in zip(plain, frames)) >= 12  # the tracks at its corners seldom release it
    dense = _run_guard(frames, props, semantic=props, dense_release=True)
    assert all(d.counts["dense_released"] == 0 for d in dense[:7])
    assert all(f1(d.mask, f.gt_dynamic) < 0.1 for d, f in zip(dense[7:], frames[7:]))
    assert sum(d.counts["dense_released"] >= 1 for d in dense[7:]) >= 6  # (on a frame where the tracks release it first, they do)
    # claimed by a motion detector (not a segmenter's class verdict alone), it is not the dense check's to release
    motion_claim = _run_guard(frames, props, dense_release=True)
    assert sum(d.counts["dense_released"] for d in motion_claim) == 0


def test_the_dense_check_keeps_a_plain_mover_and_a_mover_that_paused():
    """The same plain panel sliding 2 cm a frame is seen through at its leading edge and stays
    masked; once it stops, the memory keeps it for ``release_frames`` frames before the dense
    check may let it go."""
    frames = sequence(30, panel_tex=PLAIN, pause_from=10)
    props = [f.gt_dynamic.copy() for f in frames]
    d = _run_guard(frames, props, semantic=props, dense_release=True, release_frames=12)
    assert min(f1(d[i].mask, frames[i].gt_dynamic) for i in range(0, 21)) > 0.85
    assert sum(x.counts["dense_released"] for x in d[:21]) == 0
    late = d[22:]  # quiet for more than 12 frames: let go (a stray track off the camera motion on it holds it for a frame)
    assert sum(f1(x.mask, f.gt_dynamic) < 0.1 for x, f in zip(late, frames[22:])) >= 6
    assert sum(x.counts["dense_released"] >= 1 for x in late) >= 4


def test_specks_no_evidence_vouches_for_are_dropped():
    """A proposal of the sliding panel plus flickering specks of 6 x 6 px on the static wall
    of these 320 x 240 frames (a colour detector's noise; ``min_piece_px`` scales to 75 px):
    the specks go, the panel stays, and a speck that a segmenter's instance claims stays (an
    object-level claim, not noise)."""
    frames = sequence(10)
    rng = np.random.default_rng(3)
    specks, claimed = [], []
    for f in frames:
        s = np.zeros_like(f.gt_dynamic)
        for x0 in (200, 240, 280):  # right of the panel, on the wall, apart from each other
            y, x = int(rng.integers(10, H - 20)), x0 + int(rng.integers(0, 22))
            s[y : y + 6, x : x + 6] = True
        c = np.zeros_like(s)
        c[200:208, 20:28] = True  # another piece of the wall, at the bottom left
        specks.append(s & ~f.gt_dynamic)
        claimed.append(c & ~f.gt_dynamic)
    props = [f.gt_dynamic | s | c for f, s, c in zip(frames, specks, claimed)]
    semantic = [f.gt_dynamic | c for f, c in zip(frames, claimed)]
    on = _run_guard(frames, props, semantic=semantic)
    off = _run_guard(frames, props, semantic=semantic, min_piece_px=0)
    for f, s, c, a, b in zip(frames[2:], specks[2:], claimed[2:], on[2:], off[2:]):
        assert not (a.mask & s).any() and (b.mask & s).sum() >= 0.9 * s.sum()
        assert (a.mask & c).sum() == c.sum()
        assert f1(a.mask & f.gt_dynamic, f.gt_dynamic) > 0.95
    assert sum(d.counts["specks"] for d in on) >= 3 * 8 and sum(d.counts["specks"] for d in off) == 0


def test_with_a_segmenter_in_the_run_a_motion_piece_needs_more_to_stand():
    """A 16 x 16 px piece on the static wall of these 320 x 240 frames (256 px; the limits,
    given for 640 x 480, scale to 75 and 375 px) that only a motion detector claims stays in a
    run without a segmenter (over ``min_piece_px``) and goes in one with a segmenter (under
    ``min_piece_px_segmented``), whose instances vouch for the movers it knows; the same piece
    claimed by the segmenter stays."""
    frames = sequence(8)
    piece = np.zeros((H, W), bool)
    piece[30:46, 250:266] = True
    props = [f.gt_dynamic | piece for f in frames]
    claims = [f.gt_dynamic for f in frames]
    alone = _run_guard(frames, props, semantic=claims)
    with_seg = _run_guard(frames, props, semantic=claims, segmented=True)
    claimed = _run_guard(frames, props, semantic=props, segmented=True)
    for a, b, c, f in zip(alone[2:], with_seg[2:], claimed[2:], frames[2:]):
        assert (a.mask & piece).sum() >= 0.9 * piece.sum()
        assert not (b.mask & piece).any() and b.counts["specks"] >= 1
        assert (c.mask & piece).sum() >= 0.9 * piece.sum()
        assert f1(b.mask & f.gt_dynamic, f.gt_dynamic) > 0.95


def test_a_mask_over_the_static_scene_is_released():
    # a detector that marks the whole wall (a ghost of the background model, say) and nothing else
    frames = sequence(10)
    props = [~f.gt_dynamic for f in frames]
    decisions = _run_guard(frames, props)
    for f, d in zip(frames[2:], decisions[2:]):
        valid = f.depth > 0
        static = valid & ~d.mask
        assert static.sum() >= 0.2 * valid.sum()  # the floor on the static share holds
        assert d.static_share >= 0.2
        assert d.released is not None and d.released.sum() > 0.5 * f.gt_dynamic.size * 0.5
    assert sum(d.counts["released"] + d.counts["floor_released"] + d.counts["support_released"] for d in decisions) > 0


def test_the_floor_keeps_some_depth_when_the_mask_takes_everything():
    frames = sequence(6)
    props = [np.ones((H, W), bool) for _ in frames]
    decisions = _run_guard(frames, props)
    for d in decisions:
        assert d.static_share >= 0.2
        assert (~d.mask).sum() >= 0.2 * H * W


def test_the_first_frame_with_a_mover_is_decided_per_segment():
    # the very first frame: no motion yet, the proposal covers a third of the panel: the panel whole
    f = render(0.0, -0.3)
    p = np.zeros_like(f.gt_dynamic)
    rows, cols = np.nonzero(f.gt_dynamic)
    p[rows.min() : rows.max() + 1, cols.min() : cols.min() + (cols.max() - cols.min()) // 2] = True
    p &= f.gt_dynamic
    (d,) = _run_guard([f], [p])
    assert f1(d.mask, f.gt_dynamic) > 0.95
    assert set(d.counts) == set(COUNTERS)


def test_the_look_ahead_re_decides_the_first_frames():
    # a panel moving from the first frame on, which no detector reports: frame 0 has no motion
    # and no proposal, so it is decided static; its tracks are off the camera motion in the next
    # frames, and with the look-ahead frame 0 is re-decided with them
    frames = sequence(7)
    props = [np.zeros((H, W), bool) for _ in frames]
    guard = MaskGuard(GuardOptions(lookahead=5))
    decisions = []
    for f, p in zip(frames, props):
        decisions.append(guard.check(f, p, guard.observe(f, f.gt_pose)))
    first = decisions[0]
    assert f1(first.mask, frames[0].gt_dynamic) < 0.05
    revised = guard.revise(first, decisions[1:6])
    assert f1(revised.mask, frames[0].gt_dynamic) > 0.8
    assert revised.counts["revised"] >= 1 and revised.added.any() and not revised.released.any()
    assert first.counts["revised"] == 0 and not first.mask.any()  # the decision itself is left as it was
    # nothing later, or a guard without the look-ahead: the decision stands
    assert guard.revise(first, []) is first
    plain = _run_guard(frames, props, lookahead=0)
    assert plain[0].ahead is None and MaskGuard(GuardOptions(lookahead=0)).revise(plain[0], plain[1:]) is plain[0]


def test_the_look_ahead_carries_later_masks_back_into_a_first_frame():
    # a plain panel (no texture: no track on it to be flagged) moving from the first frame on; a
    # detector finds it from frame 1, not in frame 0; carried back with the camera motion, the
    # later masks meet frame 0's depth on the panel (it was there) and not on the wall behind
    # the places it reaches later
    plain = np.full((1024, 1024, 3), 90, np.uint8)
    frames = sequence(6, panel_step=0.03, panel_tex=plain)
    props = [np.zeros((H, W), bool)] + [f.gt_dynamic.copy() for f in frames[1:]]

    def first_revised(**options):
        guard = MaskGuard(GuardOptions(lookahead=4, **options))
        decisions = [guard.check(f, p, guard.observe(f, f.gt_pose)) for f, p in zip(frames, props)]
        return guard.revise(decisions[0], decisions[1:5])

    gt = frames[0].gt_dynamic
    assert f1(first_revised(lookahead_carry=False).mask, gt) < 0.05
    carried = first_revised()
    assert f1(carried.mask, gt) > 0.9 and carried.counts["revised"] >= 1
    assert (carried.mask & ~gt).sum() < 0.05 * gt.sum()  # the wall the panel covers later stays


def test_an_exact_mask_is_not_checked():
    f = render(0.0, -0.3)
    guard = MaskGuard(GuardOptions())
    m = guard.observe(f, f.gt_pose)
    d = guard.check(f, f.gt_dynamic, m, exact=True)
    assert not d.checked and d.mask is f.gt_dynamic


# -- in the pipeline ----------------------------------------------------------------------------


def test_the_pipeline_counts_and_logs_the_guard(tmp_path):
    import json

    from semslam.pipeline import Pipeline

    cfg = RunConfig(
        source="synthetic", detectors=["lk_vibe"], writers=[], out=str(tmp_path / "on"), source_options={"frames": 12}, recording={"enabled": False}, synthetic={"width": 320, "height": 240}
    )
    p = Pipeline(cfg)
    assert p.guard is not None
    s = p.run()
    g = s.metrics["guard"]
    assert g["frames_checked"] == 12 and set(COUNTERS) <= set(g)
    assert "fuser" in s.metrics["mask_scores_by_detector"]  # the fused mask before the guard, scored
    rows = [json.loads(line) for line in (tmp_path / "on" / "per_frame.jsonl").read_text().splitlines()]
    assert sum("guard/static_share" in (r.get("metrics") or {}) for r in rows) == 12
    assert "motion" in s.metrics["stage_ms_per_frame"] and "guard" in s.metrics["stage_ms_per_frame"]
    # the odometry and the mask-blind motion agree on this small sequence to a few cm per frame
    assert 0 <= g["pose_gap_m_median"] < 0.03 and g["pose_gap_m_max"] >= g["pose_gap_m_median"]
    # off: no guard, no counters; none alone or oracle alone: nothing to check
    # the look-ahead: the first frames wait for the later ones; every frame is finished, in order
    cfg3 = cfg.model_copy(update={"guard": GuardOptions(lookahead=4, lookahead_frames=6), "out": str(tmp_path / "ahead"), "detectors": ["lk_vibe_rgbd"]})
    s3 = Pipeline(cfg3).run()
    assert s3.metrics["frames"] == 12 and "revised" in s3.metrics["guard"]
    rows3 = [json.loads(line) for line in (tmp_path / "ahead" / "per_frame.jsonl").read_text().splitlines()]
    assert [r["index"] for r in rows3] == list(range(12))
    for dets, enabled in ((["lk_vibe"], False), (["none"], True), (["oracle"], True)):
        cfg2 = cfg.model_copy(update={"detectors": dets, "guard": GuardOptions(enabled=enabled), "out": str(tmp_path / f"{dets[0]}-{enabled}")})
        assert Pipeline(cfg2).guard is None


def test_the_look_ahead_left_unset_is_the_odometry_backends_choice(tmp_path):
    import json

    from semslam.pipeline import Pipeline
    from semslam_plugins.kiss_icp_backend import KissICPOdometry
    from semslam_plugins.open3d_odometry import Open3DOdometry

    assert Open3DOdometry.guard_lookahead == 3 and not hasattr(KissICPOdometry, "guard_lookahead")
    cfg = RunConfig(source="synthetic", detectors=["lk_vibe_rgbd"], writers=[], source_options={"frames": 8}, recording={"enabled": False}, synthetic={"width": 320, "height": 240})
    assert cfg.guard.lookahead is None
    runs = {}
    for odo, guard in (("open3d", {}), ("kiss_icp", {}), ("open3d", {"lookahead": 0})):
        out = tmp_path / f"{odo}-{len(guard)}"
        p = Pipeline(cfg.model_copy(update={"odometry": odo, "guard": GuardOptions(**guard), "out": str(out)}))
        s = p.run()
        runs[(odo, len(guard))] = (p.guard.opt.lookahead, s.metrics["guard"]["lookahead"], json.loads((out / "metrics.json").read_text())["guard"]["lookahead"])
    assert runs == {("open3d", 0): (3, 3, 3), ("kiss_icp", 0): (0, 0, 0), ("open3d", 1): (0, 0, 0)}  # set in the config, it wins


def test_the_recording_holds_the_guard_masks_and_scalars(tmp_path):
    """A real recording read back: the released / added masks on the camera image (every
    ``intermediates_every`` frames) and the per-frame counters as ``metrics/guard/...``."""
    from semslam import runner
    from semslam.recording import read_entities, read_images
    from semslam.recording.series import read_recording_series

    cfg = RunConfig(
        source="synthetic", detectors=["lk_vibe"], writers=[], out=str(tmp_path / "rec"), source_options={"frames": 8}, synthetic={"width": 320, "height": 240}, recording={"intermediates_every": 1}
    )
    s = runner.run(cfg)
    rrd = s.out_dir / "recording.rrd"
    ents = read_entities(rrd)
    assert {"world/camera/image/guard/released", "world/camera/image/guard/added"} <= set(ents)
    added = read_images(rrd, "world/camera/image/guard/added")
    assert len(added) == 8 and all(m.shape == (240, 320) for m in added.values())
    series = read_recording_series(rrd)
    for k in ("filled", "released", "held", "static_share", "support_loss"):
        v = series[f"metrics/guard/{k}"].values
        assert len(v) == 8 and np.all(np.isfinite(v))
    assert sum(series["metrics/guard/filled"].values) == s.metrics["guard"]["filled"]


def test_an_interrupt_finishes_the_frames_waiting_for_the_look_ahead(tmp_path):
    import signal

    from semslam.pipeline import Pipeline

    cfg = RunConfig(
        source="synthetic",
        detectors=["lk_vibe_rgbd"],
        writers=[],
        out=str(tmp_path / "r"),
        source_options={"frames": 12},
        recording={"enabled": False},
        synthetic={"width": 160, "height": 120},
        guard=GuardOptions(lookahead=4, lookahead_frames=10),
    )
    seen: list[int] = []

    def progress(done: int, total: int) -> None:
        seen.append(done)
        if done == 1:  # frame 0 is finished once frame 4 is checked: frames 1-4 are waiting
            signal.raise_signal(signal.SIGINT)

    s = Pipeline(cfg).run(progress=progress)
    assert s.metrics["interrupted"] is True
    assert seen == [1, 2, 3, 4, 5] and s.metrics["frames"] == 5  # the waiting frames were finished, nothing more
    assert len([ln for ln in (tmp_path / "r" / "trajectory.tum").read_text().splitlines() if not ln.startswith("#")]) == 5


def test_only_the_segmenters_claims_are_the_dense_checks_to_release():
    from types import SimpleNamespace

    from semslam.pipeline import _segmenters_only
    from semslam.types import DynamicMask

    a = np.zeros((4, 6), bool)
    a[:, :3] = True  # the segmenter's person
    b = np.zeros((4, 6), bool)
    b[:, 2:5] = True  # a motion detector's pixels
    fused = a | b
    ctx = SimpleNamespace(instances=[SimpleNamespace(source="yolact")], masks=[DynamicMask("yolact", a), DynamicMask("lk_vibe_rgbd", b)])
    np.testing.assert_array_equal(_segmenters_only(fused, ctx), a & ~b)
    assert _segmenters_only(fused, SimpleNamespace(instances=[], masks=[DynamicMask("lk_vibe_rgbd", b)])) is None


SCENE_CLAIM = """
import numpy as np
from semslam import DynamicMask, hookimpl


class SceneClaim:
    \"\"\"From frame 3 on, claims that everything but the mover moves: a mask that covers the whole static scene.\"\"\"

    name = "scene_claim"

    def __init__(self, options):
        pass

    @hookimpl
    def semslam_detect_dynamic(self, frame, ctx):
        return DynamicMask(self.name, ~frame.gt_dynamic if frame.index >= 3 else np.zeros(frame.shape, bool))


@hookimpl
def semslam_register_detectors():
    return [SceneClaim]
"""


def test_the_pose_check_refuses_a_mask_that_steers_the_camera(tmp_path):
    # a person crossing a synthetic room (tuning seed 23) and a detector claiming, from frame 3
    # on, that everything but the person moves. The guard is set to let the claim through (no
    # release or fill by tracks, no floor, no support limit): KISS-ICP then sees only the person
    # and follows them. The pose check tries each frame without the mask too; the unmasked pose
    # agrees with the mask-blind motion of the room's tracks, so it is the one used.
    from semslam import runner
    from semslam.apps.compare import CachedSource
    from semslam.config import SyntheticOptions, build_config
    from semslam.sim import SyntheticSequence

    seq = SyntheticSequence(SyntheticOptions(seed=23, frames=25, movers=["person_across"], width=320, height=240))
    frames = [seq.frame(i) for i in range(25)]
    (tmp_path / "scene_claim.py").write_text(SCENE_CLAIM)
    lenient = {"static_tracks": 100000, "min_moving_tracks": 100000, "strong_tracks": 100000, "static_floor": 0.0, "max_support_loss": 1.0, "min_piece_px": 0}
    runs = {}
    for name, dets, check in (("none", ["none"], True), ("on", ["scene_claim"], True), ("off", ["scene_claim"], False)):
        cfg = build_config(
            detectors=dets,
            odometry="kiss_icp",
            writers=[],
            out=tmp_path / name,
            recording={"enabled": False},
            plugins=[str(tmp_path / "scene_claim.py")],
            guard={**lenient, "pose_check": check},
            deterministic=True,
        )
        runs[name] = runner.run(cfg, source=CachedSource(frames, seq.intrinsics, seq.description)).metrics
    ate = {k: m["ate_rmse_m"] for k, m in runs.items()}
    assert ate["off"] > 0.1, ate  # the claim passed the guard and steered the camera
    assert ate["on"] <= 1.1 * ate["none"] + 0.001, ate
    g = runs["on"]["guard"]
    assert g["pose_checked"] >= 20 and g["pose_unmasked"] >= 0.9 * g["pose_checked"], g
    assert "pose_checked" not in runs["off"]["guard"] and "pose_checked" not in runs["none"].get("guard", {})  # no check without it, or without a mask


def test_nearest_resize_picks_opencvs_pixels_and_strides_at_powers_of_two():
    from semslam import resize_nearest

    rng = np.random.default_rng(3)
    depth = rng.uniform(0.5, 6.0, (480, 640)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.05] = np.nan
    for size in ((320, 240), (160, 120), (80, 60), (200, 150), (640, 240)):
        small = resize_nearest(depth, size)
        np.testing.assert_array_equal(small, cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST))
        # a power-of-two factor both ways is a view of the image's own pixels, any other a resampled copy
        assert np.shares_memory(small, depth) == (size in ((320, 240), (160, 120), (80, 60)))
    assert resize_nearest(depth, (640, 480)) is depth
    # upsampling: OpenCV's pixels too, in a new writable array whatever the factor
    small = depth[::4, ::4]
    for size in ((320, 240), (640, 480), (1280, 960), (480, 360), (640, 240)):
        up = resize_nearest(small, size)
        np.testing.assert_array_equal(up, cv2.resize(np.ascontiguousarray(small), size, interpolation=cv2.INTER_NEAREST))
        assert up.flags.writeable and not np.shares_memory(up, depth)


def test_nearest_resize_of_a_boolean_mask_up_and_down():
    from semslam import resize_nearest

    rng = np.random.default_rng(4)
    mask = rng.random((120, 160)) < 0.3
    for size in ((640, 480), (320, 240), (250, 130), (80, 60)):
        out = resize_nearest(mask, size)
        assert out.dtype == bool and out.shape == size[::-1]
        np.testing.assert_array_equal(out, cv2.resize(mask.view(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0)
    # an exact upsampling repeats each pixel k times both ways; a strided (non-contiguous) mask is taken too
    np.testing.assert_array_equal(resize_nearest(mask, (640, 480)), mask.repeat(4, 0).repeat(4, 1))
    np.testing.assert_array_equal(resize_nearest(mask[:, ::2], (320, 480)), mask[:, ::2].repeat(4, 0).repeat(4, 1))
