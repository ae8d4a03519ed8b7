"""The kiss_icp and keyframe_graph odometry backends, through real runs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from semslam import runner
from semslam.apps.compare import CachedSource
from semslam.config import SyntheticOptions, build_config
from semslam.errors import ConfigError
from semslam.trajectory import read_trajectory
from tests._open3d import open3d_repeats_exactly


def _run(tmp_path, name, **kw):
    opts = dict(detectors=["none"], writers=[], out=tmp_path / name, recording={"enabled": False})
    opts.update(kw)
    source = opts.pop("source_obj", None)
    return runner.run(build_config(**opts), source=source)


def test_kiss_icp_on_real_frames(tmp_path, seven_scenes):
    s = _run(tmp_path, "k", source=str(seven_scenes), odometry="kiss_icp", source_options={"frames": 30})
    m = s.metrics
    assert m["frames"] == 30 and m["tracking_failures"] == 0
    assert m["ate_rmse_m"] < 0.02, m["ate_rmse_m"]  # 7-Scenes, 1 s of hand-held motion
    stamps, poses = read_trajectory(s.out_dir / "trajectory.tum")
    assert len(poses) == 30
    # starts at the first ground-truth pose, in the camera's optical frame
    from semslam.datasets.tum import TumSequence

    gt0 = TumSequence(seven_scenes).frame(0).gt_pose
    assert np.allclose(poses[0], gt0, atol=1e-6)


def test_kiss_icp_config_is_built_for_depth_and_validated():
    from semslam_plugins.kiss_icp_backend import KissICPOdometry

    kc = KissICPOdometry({"voxel_size": 0.03, "max_range": 3.0}).kiss_config()
    assert kc.data.deskew is False and kc.data.max_range == 3.0 and kc.mapping.voxel_size == 0.03
    assert kc.adaptive_threshold.initial_threshold < 0.5  # not the LiDAR default of 2 m
    with pytest.raises(ConfigError, match="kiss_icp"):
        KissICPOdometry({"voxel_size": -1})
    with pytest.raises(ConfigError, match="max_range"):
        KissICPOdometry({"min_range": 2.0, "max_range": 1.0})


def test_kiss_icp_adds_every_nth_registered_frame_to_its_map(seven_scenes):
    """With map_every 3 only frames 0, 3, 6 enter the local map: after frame 1 and 2 it holds
    frame 0's points, after frame 3 more; every frame is still registered."""
    from types import SimpleNamespace

    from semslam.datasets.tum import TumSequence
    from semslam_plugins.kiss_icp_backend import KissICPOdometry

    seq = TumSequence(seven_scenes)
    sizes = {}
    for every in (1, 3):
        od = KissICPOdometry({"map_every": every})
        sizes[every] = []
        for i in range(5):
            f = seq.frame(i)
            pose = od.semslam_estimate_pose(frame=f, static_mask=np.ones(f.depth.shape, bool), ctx=SimpleNamespace(metrics={}))
            assert pose.ok
            sizes[every].append(len(od._kiss.local_map.point_cloud()))
    s1, s3 = sizes[1], sizes[3]
    assert s3[0] == s1[0] and s3[1] == s3[2] == s3[0] and s3[3] > s3[2] and s3[4] == s3[3]
    assert s1[1] > s1[0]  # every frame adds to the map by default of kiss-icp


def test_kiss_icp_points_are_kiss_icps_preprocessed_backprojection(seven_scenes):
    """With ``block_tol`` 0 (one pixel per block) the one-pass lifting gives what kiss-icp's own
    preprocessing of the backprojected points gives (depth and distance within the range), in the
    same order."""
    from kiss_icp.kiss_icp import KissICP

    from semslam.datasets.tum import TumSequence
    from semslam.geometry import backproject
    from semslam_plugins.kiss_icp_backend import KissICPOdometry

    od = KissICPOdometry({"max_range": 2.5, "min_range": 0.6, "block_tol": 0})  # both limits cut real pixels here
    pre = KissICP(od.kiss_config()).preprocessor
    rng = np.random.default_rng(0)
    for i in (0, 40):
        f = TumSequence(seven_scenes).frame(i)
        f.depth[rng.random(f.depth.shape) < 0.01] = np.nan
        mask = rng.random(f.depth.shape) > 0.2
        pts, _, _ = backproject(f.depth, f.intrinsics, mask, stride=4, depth_min=0.6, depth_max=2.5)
        want = pre.preprocess(pts, np.zeros(len(pts)), np.eye(4))
        got = od.points(f, mask)
        assert 1000 < len(got) < len(pts)  # the distance limit drops points the depth limit keeps
        np.testing.assert_array_equal(got, want)


def _plane_frame(depth):
    from types import SimpleNamespace

    from semslam.types import Intrinsics

    h, w = depth.shape
    return SimpleNamespace(depth=depth.astype(np.float32), intrinsics=Intrinsics(2.0 * w, 2.0 * w, w / 2 - 0.5, h / 2 - 0.5, w, h))


def test_kiss_icp_block_points_average_the_depth_noise_of_one_surface():
    """A block's point is the centroid of its pixels on the centre pixel's surface: on a noisy
    plane it scatters about a quarter as much as one pixel does (4 x 4 blocks); across a depth edge
    no point lands between the two surfaces; dynamic pixels take no part."""
    from semslam_plugins.kiss_icp_backend import KissICPOdometry

    rng = np.random.default_rng(3)
    h, w = 96, 128
    noisy = 2.0 + 0.02 * rng.standard_normal((h, w))
    static = np.ones((h, w), bool)
    one = KissICPOdometry({"block_tol": 0, "stride": 20}).points(_plane_frame(noisy), static)  # stride scales with the width: 20 * 128 / 640 = 4
    avg = KissICPOdometry({"stride": 20}).points(_plane_frame(noisy), static)
    assert len(one) == len(avg) == (h // 4) * (w // 4)
    assert 0.017 < one[:, 2].std() < 0.023 and avg[:, 2].std() < 0.35 * one[:, 2].std()
    assert abs(avg[:, 2].mean() - 2.0) < 0.002

    step = np.where(np.arange(w)[None, :] < 62, 1.0, 3.0) * np.ones((h, 1))  # the edge runs through blocks
    pts = KissICPOdometry({"stride": 20}).points(_plane_frame(step), static)
    assert np.all(np.isclose(pts[:, 2], 1.0) | np.isclose(pts[:, 2], 3.0)), np.unique(pts[:, 2])
    flat = np.full((h, w), 2.0)
    moving = np.zeros((h, w), bool)
    moving[1::2, 1::2] = True  # not the blocks' centre pixels (2, 2) + 4k
    flat[moving] = 2.05  # within the tolerance of 2 m, but dynamic
    pts = KissICPOdometry({"stride": 20}).points(_plane_frame(flat), ~moving)
    assert len(pts) == (h // 4) * (w // 4) and np.all(pts[:, 2] == 2.0)


def test_keyframe_graph_on_real_frames_and_its_recording(tmp_path, seven_scenes):
    from semslam.recording import read_entities

    s = _run(
        tmp_path,
        "g",
        source=str(seven_scenes),
        odometry="keyframe_graph",
        source_options={"frames": 30},
        recording={"enabled": True},
        components={"keyframe_graph": {"keyframe_translation": 0.03, "keyframe_rotation_deg": 3.0}},
    )
    m = s.metrics
    assert m["frames"] == 30 and m["tracking_failures"] == 0
    assert m["ate_rmse_m"] < 0.02, m["ate_rmse_m"]
    kg = m["keyframe_graph"]
    assert 2 <= kg["keyframes"] < 30 and kg["edges"] >= kg["keyframes"] - 1
    ents = read_entities(s.out_dir / "recording.rrd")
    for path in ("world/keyframe_graph/keyframes", "world/keyframe_graph/keyframe_boxes", "world/keyframe_graph/edges"):
        assert path in ents, path


@pytest.fixture(scope="module")
def loop_frames():
    from semslam.sim import SyntheticSequence

    seq = SyntheticSequence(SyntheticOptions(seed=2, frames=90, width=160, height=120, people=1, loop=True))
    # depth noise of a structured-light sensor (sigma 5 mm at 1 m, growing with the square of the
    # depth): exact depth leaves the odometry so little drift (7 mm over the loop) that closing
    # the loop cannot be told from chance
    rng = np.random.default_rng(0)
    frames = []
    for i in range(90):
        f = seq.frame(i)
        d = f.depth
        f.depth = np.where(d > 0, d + 0.005 * d * d * rng.standard_normal(d.shape), 0).astype(d.dtype)
        frames.append(f)
    return CachedSource(frames, seq.intrinsics, seq.description)  # rendered once, shared by the runs


def _end_point_error(out_dir, frames) -> float:
    _, poses = read_trajectory(out_dir / "trajectory.tum")
    rel = np.linalg.inv(poses[0]) @ poses[-1]
    rel_gt = np.linalg.inv(frames.frames[0].gt_pose) @ frames.frames[-1].gt_pose
    return float(np.linalg.norm(rel[:3, 3] - rel_gt[:3, 3]))


def test_loop_closure_reduces_end_point_error(tmp_path, loop_frames):
    opts = {"depth_max": 7.0, "scale": 1.0}
    common = dict(source="synthetic", detectors=["oracle"], odometry="keyframe_graph", source_obj=loop_frames, deterministic=True)
    with_loop = _run(tmp_path, "loop", components={"keyframe_graph": opts}, **common)
    without = _run(tmp_path, "open", components={"keyframe_graph": {**opts, "loop_closure": False}}, **common)
    kg = with_loop.metrics["keyframe_graph"]
    assert kg["loop_closures"] >= 1 and kg["optimisations"] >= 1
    assert without.metrics["keyframe_graph"]["loop_closures"] == 0
    a, b = _end_point_error(with_loop.out_dir, loop_frames), _end_point_error(without.out_dir, loop_frames)
    assert a < 0.7 * b, (a, b)  # 10.3 against 39.7 mm
    # the loop pairs frames far apart in time
    assert all(abs(i - j) >= 30 for i, j in kg["loop_pairs_frames"])
    m = json.loads((with_loop.out_dir / "metrics.json").read_text())
    assert m["keyframe_graph"]["loop_closures"] == kg["loop_closures"]


def test_deterministic_runs_repeat_exactly_and_leave_open3d_as_they_found_it(tmp_path):
    import open3d as o3d

    from semslam.sim import SyntheticSequence

    # 320 x 240: at 160 x 120 the guard decides on 40 x 30 segments and Open3D's error swings by
    # metres between sequences (seeds 3 and 4: 2.0 and 1.1 m), so no error bound means much there
    seq = SyntheticSequence(SyntheticOptions(seed=2, frames=30, width=320, height=240, people=1))
    frames = CachedSource([seq.frame(i) for i in range(30)], seq.intrinsics, seq.description)
    before = o3d.utility.get_max_threads()
    runs = {}
    for odometry in ("kiss_icp", "open3d"):
        for k in range(2 if odometry == "kiss_icp" else 3):
            s = _run(tmp_path, f"{odometry}{k}", source="synthetic", detectors=["lk_vibe_rgbd"], odometry=odometry, source_obj=frames, deterministic=True)
            assert s.metrics["frames"] == 30 and s.metrics["ate_rmse_m"] < 0.05
            runs.setdefault(odometry, []).append((read_trajectory(s.out_dir / "trajectory.tum")[1], s.metrics["ate_rmse_m"]))
            assert o3d.utility.get_max_threads() == before  # the limit lasts for the run only
    same = lambda rs: all(np.array_equal(rs[0][0], p) for p, _ in rs[1:])  # noqa: E731
    assert same(runs["kiss_icp"])  # every stage before the odometry repeats exactly, and KISS-ICP does
    if not same(runs["open3d"]):  # where Open3D's own sums depend on its buffers' addresses, one thread repeats them only to the last bits
        assert not open3d_repeats_exactly(), "Open3D repeats exactly on this CPU, but the runs came out apart"
        ates = [a for _, a in runs["open3d"]]
        assert max(ates) - min(ates) < 0.002, ates


def test_keyframe_graph_tracks_a_frame_whose_mover_is_masked(tmp_path):
    # a box sliding across a synthetic room whose far half lies beyond depth_max: with the box
    # masked, under a third of the pixels keep usable depth; the overlap counts the share of those
    # that match, not of all pixels (on which every frame failed: Open3D fitness 0.27 under 0.3)
    from semslam.sim import SyntheticSequence

    seq = SyntheticSequence(SyntheticOptions(seed=5, frames=20, movers=["box_slide"]))
    frames = CachedSource([seq.frame(i) for i in range(20)], seq.intrinsics, seq.description)
    s = _run(tmp_path, "kg", source="synthetic", detectors=["oracle"], odometry="keyframe_graph", source_obj=frames, deterministic=True, components={"keyframe_graph": {"depth_max": 4.0}})
    assert s.metrics["tracking_failures"] == 0, s.metrics["tracking_failures"]
    assert s.metrics["ate_rmse_m"] < 0.02, s.metrics["ate_rmse_m"]


def test_keyframe_graph_keeps_the_far_walls_of_a_room(tmp_path):
    # a synthetic room (tuning seed 57, a carried box) with 72 % of the first frame beyond 4 m: with
    # depth ignored beyond 4 m (the backend's former default) the tracking slid 15 cm in the first
    # frame and the 40 frames ended 0.92 m off (Open3D, reading to 6 m: 0.9 cm)
    from semslam.sim import SyntheticSequence

    seq = SyntheticSequence(SyntheticOptions(seed=57, frames=40, movers=["carried_box"]))
    frames = CachedSource([seq.frame(i) for i in range(40)], seq.intrinsics, seq.description)
    s = _run(tmp_path, "kg", source="synthetic", odometry="keyframe_graph", source_obj=frames, deterministic=True)
    assert s.metrics["tracking_failures"] == 0, s.metrics["tracking_failures"]
    assert s.metrics["ate_rmse_m"] < 0.02, s.metrics["ate_rmse_m"]


def test_kiss_icp_starts_from_the_mask_blind_motion(tmp_path):
    # a person crossing a synthetic room (tuning seed 23): from the constant-velocity guess
    # point-to-point ICP slid along the room's walls (7.6 cm over 40 frames, `none`); started from
    # the mask-blind camera motion of the frame's tracks, which the pipeline then tracks even
    # without a detector, it stays on (0.6 cm)
    from semslam.sim import SyntheticSequence

    seq = SyntheticSequence(SyntheticOptions(seed=23, frames=40, movers=["person_across"]))
    frames = CachedSource([seq.frame(i) for i in range(40)], seq.intrinsics, seq.description)
    runs = {p: _run(tmp_path, f"p{p}", source="synthetic", odometry="kiss_icp", source_obj=frames, deterministic=True, components={"kiss_icp": {"motion_prior": p}}) for p in (False, True)}
    assert runs[True].metrics["stage_ms_per_frame"]["motion"] > 0 and runs[False].metrics["stage_ms_per_frame"]["motion"] == 0
    ate = {p: s.metrics["ate_rmse_m"] for p, s in runs.items()}
    assert ate[True] < 0.02 and ate[True] < 0.5 * ate[False], ate


def test_kiss_icp_moves_part_of_the_way_from_the_mask_blind_motion_to_icp(tmp_path):
    # a person carrying a box through a deep synthetic room (tuning seed 21), its true masks:
    # each of ICP's frame-to-frame steps is 2-45 mm off where the tracks' motion it starts from
    # is about 1 mm off, and ICP's pose alone has an ATE of 2.3 cm (0.8 with no masks); moved
    # only part of the way from the tracks' motion to ICP's pose (icp_gain), the tracks give the
    # step and the map still pulls the drift back: 0.26 cm
    from semslam.sim import SyntheticSequence

    seq = SyntheticSequence(SyntheticOptions(seed=21, frames=30, movers=["carried_box"]))
    frames = CachedSource([seq.frame(i) for i in range(30)], seq.intrinsics, seq.description)
    runs = {
        g: _run(tmp_path, f"g{g}", source="synthetic", detectors=["oracle"], odometry="kiss_icp", source_obj=frames, deterministic=True, components={"kiss_icp": {"icp_gain": g}} if g else {})
        for g in (1.0, None)
    }
    ate = {g: s.metrics["ate_rmse_m"] for g, s in runs.items()}
    assert ate[None] < 0.015 and ate[None] < 0.3 * ate[1.0], ate
    rows = [json.loads(line)["metrics"] for line in (runs[None].out_dir / "per_frame.jsonl").read_text().splitlines()]
    corrections = [r["kiss_icp_correction_m"] for r in rows[1:]]  # ICP's own correction of the tracks' motion, logged per frame
    assert len(corrections) == 29 and 0.001 < np.median(corrections) < 0.05, corrections


def test_a_fraction_of_a_rigid_motion():
    from scipy.spatial.transform import Rotation

    from semslam import motion_gain, partial_motion

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.0, 0.3, 0.1]).as_matrix()
    T[:3, 3] = [0.2, -0.1, 0.05]
    assert np.allclose(partial_motion(T, 1.0), T) and np.allclose(partial_motion(T, 0.0), np.eye(4))
    # the gain is chosen for tracks 320 px across; for coarser ones the tracks' share of the variance grows
    assert math.isclose(motion_gain(0.2, 320), 0.2) and math.isclose(motion_gain(0.2, 160), 0.5) and math.isclose(motion_gain(0.5, 160), 0.8) and motion_gain(1.0, 80) == 1.0
    half = partial_motion(T, 0.5)
    assert np.allclose(Rotation.from_matrix(half[:3, :3]).as_rotvec(), [0.0, 0.15, 0.05]) and np.allclose(half[:3, 3], [0.1, -0.05, 0.025])


@pytest.mark.parametrize("odometry", ["open3d", "keyframe_graph"])
def test_open3d_tracking_starts_from_the_mask_blind_motion_and_moves_part_of_the_way_to_its_own(tmp_path, odometry):
    # a person crossing a synthetic room (tuning seed 23), nothing masked: from the
    # constant-velocity guess Open3D's odometry ends 1.8 cm off (with and without the keyframe
    # graph); from the tracks' motion, and half-way from it to the odometry's pose (track_gain), 0.16
    from semslam.sim import SyntheticSequence

    seq = SyntheticSequence(SyntheticOptions(seed=23, frames=30, movers=["person_across"]))
    frames = CachedSource([seq.frame(i) for i in range(30)], seq.intrinsics, seq.description)
    runs = {
        p: _run(tmp_path, f"o{p}", source="synthetic", odometry=odometry, source_obj=frames, deterministic=True, components={} if p else {odometry: {"motion_prior": False}}) for p in (False, True)
    }
    assert runs[True].metrics["stage_ms_per_frame"]["motion"] > 0 and runs[False].metrics["stage_ms_per_frame"]["motion"] == 0
    ate = {p: s.metrics["ate_rmse_m"] for p, s in runs.items()}
    assert ate[True] < 0.005 and ate[True] < 0.3 * ate[False], ate
