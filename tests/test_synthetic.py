"""The synthetic dynamic RGB-D generator, its compositing into real frames, and the TUM export."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from semslam.apps.export_tum import export_tum
from semslam.classes import class_id
from semslam.config import SyntheticOptions
from semslam.errors import SourceError
from semslam.sim import SyntheticSequence

W, H = 160, 120
PERSON, DOG = class_id("person"), class_id("dog")


def _shared_data() -> Path:
    env = os.environ.get("SEMSLAM_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data"


SEVEN_SCENES = _shared_data() / "7scenes_000-099"


def small(**kw) -> SyntheticOptions:
    base = dict(seed=3, frames=12, width=W, height=H, people=2, furniture=6)
    base.update(kw)
    return SyntheticOptions(**base)


@pytest.fixture(scope="module")
def seq() -> SyntheticSequence:
    return SyntheticSequence(small())


def test_frame_shapes_dtypes_and_metadata(seq):
    assert len(seq) == 12
    assert seq.intrinsics.width == W and seq.intrinsics.height == H
    assert seq.intrinsics.depth_scale == 5000
    assert "synthetic" in seq.description
    f = seq.frame(1)
    assert f.index == 1
    assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8
    assert f.depth.shape == (H, W) and f.depth.dtype == np.float32
    assert f.gt_dynamic.dtype == bool and f.gt_dynamic.shape == (H, W)
    assert f.gt_labels.dtype == np.uint16 and f.gt_instances.dtype == np.int32
    assert f.gt_pose.shape == (4, 4)
    assert np.allclose(f.gt_pose[:3, :3] @ f.gt_pose[:3, :3].T, np.eye(3), atol=1e-9)
    assert f.timestamp == pytest.approx(1 / 30)
    assert f.rgb_name == "0.033333"
    assert seq.frame(0).timestamp == 0.0
    # a closed room: every pixel hits something; depth valid almost everywhere, in range
    valid = f.depth > 0
    assert valid.mean() > 0.9
    assert f.depth[valid].max() <= 8.0
    assert np.all(f.gt_labels > 0)
    assert [g.index for g in seq][:3] == [0, 1, 2]
    with pytest.raises(IndexError):
        seq.frame(12)


def test_same_seed_is_byte_identical_and_seeds_differ(seq):
    other = SyntheticSequence(small())
    for i in (0, 7):
        a, b = seq.frame(i), other.frame(i)
        assert a.rgb.tobytes() == b.rgb.tobytes()
        assert a.depth.tobytes() == b.depth.tobytes()
        assert np.array_equal(a.gt_instances, b.gt_instances)
        assert np.array_equal(a.gt_pose, b.gt_pose)
    # the number of ray casting threads does not change a bit
    other._renderer.nthreads = 1
    assert other.frame(5).rgb.tobytes() == seq.frame(5).rgb.tobytes()
    diff = SyntheticSequence(small(seed=4))
    assert not np.allclose(diff.room_size, seq.room_size)
    assert np.mean(diff.frame(0).rgb != seq.frame(0).rgb) > 0.5
    assert not np.allclose(diff.poses[0], seq.poses[0])


def test_dynamic_mask_is_people_and_dogs_and_ids_are_stable(seq):
    movers = set(seq.mover_instance_ids)
    static_ids = {o.instance_id for o in seq.objects}
    assert movers and not movers & static_ids
    seen_dynamic = 0
    for i in range(0, 12, 3):
        f = seq.frame(i)
        assert np.array_equal(f.gt_dynamic, np.isin(f.gt_labels, [PERSON, DOG]))
        assert set(np.unique(f.gt_instances[f.gt_dynamic])) <= movers
        assert set(np.unique(f.gt_instances[~f.gt_dynamic])) <= static_ids | {0}
        seen_dynamic += f.gt_dynamic.sum()
        # an object's pixels always carry its own class
        for o in seq.objects:
            m = f.gt_instances == o.instance_id
            if m.any():
                assert np.all(f.gt_labels[m] == o.class_id)
    assert seen_dynamic > 0


def test_movers_take_a_realistic_share_of_the_view():
    shares = []
    for seed in range(3):
        s = SyntheticSequence(small(seed=seed, frames=60))
        shares += [s.frame(i).gt_dynamic.mean() for i in range(0, 60, 12)]
    shares = np.array(shares)
    assert np.mean(shares > 0.02) >= 0.4, shares
    assert shares.max() < 0.8


def test_static_ground_truth_matches_the_renders(seq):
    assert seq.objects and all(o.extent.shape == (3,) and np.all(o.extent > 0) for o in seq.objects)
    Lx, Ly, Lz = seq.room_size
    assert 4 <= Lx <= 8 and 4 <= Ly <= 8
    for o in seq.objects:
        lo, hi = o.center - o.extent / 2, o.center + o.extent / 2
        assert np.all(lo > -0.01) and hi[0] < Lx + 0.01 and hi[1] < Ly + 0.01
        assert o.class_name in ("table", "chair", "cabinet", "sofa", "tv", "plant", "box")
    pts, cls, inst = seq.sample_static_surface(2000, np.random.default_rng(0), return_labels=True)
    assert pts.shape == (2000, 3)
    assert np.all(pts > -0.2) and np.all(pts < seq.room_size + 0.2)
    assert set(np.unique(cls)) >= {class_id("wall"), class_id("floor")}
    v, faces, fcls, finst = seq.static_mesh()
    assert faces.max() < len(v) and len(fcls) == len(faces) == len(finst)
    assert set(np.unique(finst)) == {0} | {o.instance_id for o in seq.objects}
    # the rendered depth of static pixels lies on those surfaces: back-projected points are near samples
    from scipy.spatial import cKDTree

    dense = seq.sample_static_surface(200_000, np.random.default_rng(1))
    f = seq.frame(2)
    p = _lift(f, ~f.gt_dynamic & (f.depth > 0))
    d, _ = cKDTree(dense).query(p[:: max(1, len(p) // 1500)])
    assert np.median(d) < 0.05


def _lift(f, mask):
    K = f.intrinsics
    v, u = np.nonzero(mask)
    z = f.depth[v, u].astype(np.float64)
    pc = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], 1)
    return pc @ f.gt_pose[:3, :3].T + f.gt_pose[:3, 3]


def _reproject_agreement(fa, fb) -> tuple[float, int]:
    """Lift fa's static pixels, project them into fb, compare with fb's depth."""
    K = fa.intrinsics
    pw = _lift(fa, ~fa.gt_dynamic & (fa.depth > 0))
    inv = np.linalg.inv(fb.gt_pose)
    pc = pw @ inv[:3, :3].T + inv[:3, 3]
    z = pc[:, 2]
    ok = z > 0.1
    u = np.round(K.fx * pc[ok, 0] / z[ok] + K.cx).astype(int)
    v = np.round(K.fy * pc[ok, 1] / z[ok] + K.cy).astype(int)
    z = z[ok]
    inside = (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
    u, v, z = u[inside], v[inside], z[inside]
    db = fb.depth[v, u]
    keep = (db > 0) & ~fb.gt_dynamic[v, u]
    if not keep.any():
        return 0.0, 0
    err = np.abs(db[keep] - z[keep])
    return float(np.mean(err < 0.03 + 0.03 * z[keep])), int(keep.sum())


def test_geometry_is_consistent_across_frames(seq):
    a, b = seq.frame(4), seq.frame(7)
    frac, n = _reproject_agreement(a, b)
    assert n > 0.3 * W * H
    assert frac > 0.9, frac
    # a wrong pose convention (world-to-camera instead of camera-to-world) is caught
    b.gt_pose = np.linalg.inv(b.gt_pose)
    bad, _ = _reproject_agreement(a, b)
    assert bad < 0.5


def test_camera_speed_is_tum_like():
    s = SyntheticSequence(small(frames=90, seed=5))
    P = s.poses
    dt = 1 / 30
    v = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1) / dt
    R = np.einsum("nji,njk->nik", P[:-1, :3, :3], P[1:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))) / dt
    assert 0.1 < v.mean() < 0.8, v.mean()
    assert 5 < ang.mean() < 50, ang.mean()
    # the camera stays inside the room, away from the walls, and looks roughly level
    assert np.all(P[:, :2, 3] > 0.3) and np.all(P[:, :2, 3] < s.room_size[:2] - 0.3)
    assert np.all(np.abs(P[:, 2, 2]) < 0.5)  # forward axis's vertical component


def test_loop_returns_to_start():
    s = SyntheticSequence(small(frames=60, loop=True, seed=2))
    P = s.poses
    assert np.linalg.norm(P[-1, :3, 3] - P[0, :3, 3]) < 0.02
    assert np.allclose(P[-1, :3, :3], P[0, :3, :3], atol=0.01)
    mid = np.linalg.norm(P[:, :3, 3] - P[0, :3, 3], axis=1).max()
    assert mid > 0.1  # it does go somewhere
    open_ = SyntheticSequence(small(frames=60, loop=False, seed=2)).poses
    assert np.linalg.norm(open_[-1, :3, 3] - open_[0, :3, 3]) > 0.02


def test_export_tum_round_trip(tmp_path, seq):
    calls = []
    out = export_tum(seq, tmp_path / "tum", frames=3, progress=lambda i, n: calls.append((i, n)))
    assert calls == [(1, 3), (2, 3), (3, 3)]
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt", "camera.txt", "associations.txt"):
        assert (out / name).is_file()
    rgb_lines = (out / "rgb.txt").read_text().splitlines()
    assert rgb_lines[0].startswith("# ")
    entries = [l.split() for l in rgb_lines if not l.startswith("#")]
    assert [e[0] for e in entries] == ["0.000000", "0.033333", "0.066667"]
    assert not list(out.rglob(".*tmp*"))  # no temporary files left
    f = seq.frame(1)
    depth = cv2.imread(str(out / "depth" / "0.033333.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16
    assert np.allclose(depth / 5000.0, f.depth, atol=1e-4)
    rgb = cv2.imread(str(out / "rgb" / "0.033333.png"))[:, :, ::-1]
    assert np.array_equal(rgb, f.rgb)
    mask = cv2.imread(str(out / "masks" / "0.033333.png"), cv2.IMREAD_UNCHANGED)
    assert mask.dtype == np.uint8 and set(np.unique(mask)) <= {0, 255}
    assert np.array_equal(mask == 255, f.gt_dynamic)
    labels = cv2.imread(str(out / "labels" / "0.033333.png"), cv2.IMREAD_UNCHANGED)
    assert labels.dtype == np.uint16 and np.array_equal(labels, f.gt_labels)
    inst = cv2.imread(str(out / "instances" / "0.033333.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(inst.astype(np.int32), f.gt_instances)
    cam = (out / "camera.txt").read_text().splitlines()
    assert cam[0].startswith("#") and cam[1].split()[4:6] == [str(W), str(H)]
    gt = [l.split() for l in (out / "groundtruth.txt").read_text().splitlines() if not l.startswith("#")]
    t = np.array(gt[1][1:4], float)
    assert np.allclose(t, f.gt_pose[:3, 3], atol=1e-6)
    q = np.array(gt[1][4:8], float)
    assert np.allclose(np.abs(q @ Rotation.from_matrix(f.gt_pose[:3, :3]).as_quat()), 1.0, atol=1e-6)


def test_bad_background_folder_raises_source_error(tmp_path):
    with pytest.raises(SourceError, match="not a folder"):
        SyntheticSequence(small(background=str(tmp_path / "nope")))
    (tmp_path / "depth.txt").write_text("# nothing\n")
    with pytest.raises(SourceError, match="rgb.txt"):
        SyntheticSequence(small(background=str(tmp_path)))


@pytest.fixture(scope="module")
def comp():
    if not (SEVEN_SCENES / "rgb.txt").is_file():
        pytest.skip(f"real data folder {SEVEN_SCENES} is absent (set SEMSLAM_SHARED_DATA to the shared data folder)")
    return SyntheticSequence(SyntheticOptions(seed=1, frames=40, people=2, background=str(SEVEN_SCENES)))


def test_composite_into_real_frames(comp):
    assert len(comp) == 40
    assert comp.intrinsics.fx == 585.0 and comp.intrinsics.width == 640
    shown = 0
    occluded = False
    for i in range(0, 40, 9):
        f = comp.frame(i)
        real_rgb = cv2.imread(str(SEVEN_SCENES / "rgb" / f"{f.rgb_name}.png"))[:, :, ::-1]
        real_d = cv2.imread(str(SEVEN_SCENES / "depth" / f"{f.rgb_name}.png"), cv2.IMREAD_UNCHANGED) / 5000.0
        m = f.gt_dynamic
        shown += m.sum()
        # the real pixels are kept outside the mask
        assert np.array_equal(f.rgb[~m], real_rgb[~m])
        assert np.allclose(f.depth[~m], real_d[~m], atol=1e-6)
        assert np.array_equal(m, np.isin(f.gt_labels, [PERSON, DOG]))
        # movers are never drawn behind a real surface
        both = m & (f.depth > 0) & (real_d > 0)
        assert np.mean(f.depth[both] <= real_d[both] + 0.05) > 0.98
        # somewhere a mover is hidden by nearer real geometry: its instance's silhouette is cut
        occluded |= _hidden_behind_real(comp, i, real_d)
        gt = comp.poses[i]
        assert np.allclose(f.gt_pose, gt)
    assert shown > 0
    assert occluded


def test_a_strided_background_takes_every_nth_real_frame_with_its_pose(comp):
    """``background_stride`` 2: the real frames 0, 2, 4, ... with their poses and time stamps (the
    movers keep to the stamps), the same seed drawing the same movers."""
    fast = SyntheticSequence(SyntheticOptions(seed=1, frames=6, people=2, background=str(SEVEN_SCENES), background_stride=2))
    assert len(fast) == 6 and "every 2 frames" in fast.description
    assert np.allclose(fast.poses, comp.poses[0:12:2])
    assert np.allclose(fast.timestamps, comp.timestamps[0:12:2])
    f = fast.frame(3)
    assert f.rgb_name == comp.frame(6).rgb_name
    real_rgb = cv2.imread(str(SEVEN_SCENES / "rgb" / f"{f.rgb_name}.png"))[:, :, ::-1]
    assert np.array_equal(f.rgb[~f.gt_dynamic], real_rgb[~f.gt_dynamic])
    assert [m.kind for m in fast._composite.movers] == [m.kind for m in comp._composite.movers]


def _hidden_behind_real(comp, i, real_d) -> bool:
    from semslam.sim.movers import DynamicGeometry

    c = comp._composite
    dyn = DynamicGeometry(c.movers, float(c.timestamps[i] - c.timestamps[0]))
    r = c._renderer.render(c.poses[i], None, dyn)
    hidden = r.hit & (real_d > 0) & (r.depth > real_d + 0.05)
    return bool(hidden.sum() > 50)


def test_a_plant_with_a_tall_pot_and_a_short_stem_builds():
    """Seed 1382 draws such a plant (its scene once failed to build)."""
    s = SyntheticSequence(SyntheticOptions(seed=1382, frames=2, width=W, height=H, people=1))
    assert s.frame(0).rgb.shape == (H, W, 3)


def test_office_chairs_stand_in_the_room_as_chairs_and_leave_the_default_room_alone():
    """``office_chairs`` adds swivel chairs (class chair) after the furniture; without it the room is unchanged."""
    base = SyntheticSequence(SyntheticOptions(seed=5, frames=2, width=W, height=H, people=1, furniture=2))
    again = SyntheticSequence(SyntheticOptions(seed=5, frames=2, width=W, height=H, people=1, furniture=2, office_chairs=0))
    assert np.array_equal(base.frame(1).rgb, again.frame(1).rgb)
    s = SyntheticSequence(SyntheticOptions(seed=5, frames=30, width=W, height=H, people=1, furniture=2, office_chairs=4))
    chairs = [o for o in s.objects if o.class_name == "chair"][-4:]
    assert len(s.objects) >= 5 and len(chairs) == 4 and all(o.class_id == class_id("chair") for o in chairs)
    for o in chairs:  # a swivel chair: 0.8-1.5 m tall, its base about 0.55-0.75 m across
        assert 0.75 < o.extent[2] < 1.6 and 0.45 < max(o.extent[:2]) < 0.9
    seen = set()
    for i in range(0, 30, 5):
        f = s.frame(i)
        seen |= {int(k) for k in np.unique(f.gt_instances[f.gt_labels == class_id("chair")])}
    assert seen & {o.instance_id for o in chairs}, "no office chair in view"
    assert s.objects[0].class_name == base.objects[0].class_name  # the furniture before them is the same


# -- the catalogue of mover kinds ---------------------------------------------------------------

from semslam.errors import ConfigError  # noqa: E402
from semslam.sim.catalogue import KINDS  # noqa: E402
from semslam.sim.movers import DynamicGeometry, PausingPath  # noqa: E402

BOX = class_id("box")
EVAL_BACKGROUND = _shared_data() / "7scenes_400-499"


def _check_ground_truth(s: SyntheticSequence, frames) -> int:
    """Every dynamic pixel is a mover's, labelled with its class; returns how many frames show a mover."""
    ids = {m.instance_id: m.class_id for m in s.movers}
    shown = 0
    for i in frames:
        f = s.frame(i)
        assert np.array_equal(f.gt_dynamic, np.isin(f.gt_instances, list(ids)))
        for k in np.unique(f.gt_instances[f.gt_dynamic]):
            assert set(np.unique(f.gt_labels[f.gt_instances == k])) == {ids[int(k)]}
        shown += bool(f.gt_dynamic.any())
    return shown


@pytest.mark.parametrize("kind", list(KINDS))
def test_every_catalogue_kind_renders_in_a_room_with_its_ground_truth(kind):
    s = SyntheticSequence(small(movers=[kind], frames=30, seed=1000))
    assert s.movers and {m.catalogue_kind for m in s.movers} == {kind}
    assert {m.class_id for m in s.movers} <= {PERSON, DOG, BOX}
    assert kind in s.description
    assert _check_ground_truth(s, range(0, 30, 4)) > 0


@pytest.mark.parametrize("kind", list(KINDS))
def test_every_catalogue_kind_composites_over_a_real_background(kind):
    if not (EVAL_BACKGROUND / "rgb.txt").is_file():
        pytest.skip(f"real data folder {EVAL_BACKGROUND} is absent")
    s = SyntheticSequence(SyntheticOptions(movers=[kind], frames=30, seed=1000, background=str(EVAL_BACKGROUND)))
    assert s.mover_instance_ids == list(range(1, len(s.movers) + 1))
    assert _check_ground_truth(s, range(0, 30, 4)) > 0


def test_unknown_kind_is_a_config_error():
    with pytest.raises(ConfigError, match="unknown mover kind"):
        SyntheticSequence(small(movers=["person_walk", "unicorn"]))


@pytest.mark.parametrize("kind", ["person_pause", "box_pause"])
def test_a_pausing_mover_holds_still_during_the_pause(kind):
    s = SyntheticSequence(small(movers=[kind], frames=60, seed=1000))
    (m,) = s.movers
    assert isinstance(m.path, PausingPath) and m.path.hold >= 1.0
    T = float(s.timestamps[-1])
    a, b = next((a, b) for a, b in m.path.holds(T) if b - a >= 0.5)
    inside = [i for i, t in enumerate(s.timestamps) if a + 1e-6 < t < b - 1e-6]
    assert len(inside) >= 10
    seen = [i for i in inside if s.frame(i).gt_dynamic.any()]
    assert seen, "the pause is out of view"
    i, j = seen[0], inside[-1] if inside[-1] != seen[0] else inside[0]
    ti, tj = float(s.timestamps[i]), float(s.timestamps[j])
    assert np.array_equal(m.part_transforms(ti), m.part_transforms(tj))
    # seen from one pose, its pixels are the same at both instants, and it is still a dynamic object
    pose = s.poses[i]
    ri = s._renderer.render(pose, s.static, DynamicGeometry(s.movers, ti))
    rj = s._renderer.render(pose, s.static, DynamicGeometry(s.movers, tj))
    assert ri.dynamic.any() and np.array_equal(ri.dynamic, rj.dynamic) and np.array_equal(ri.rgb, rj.rgb)
    assert np.array_equal(s.frame(i).gt_dynamic, ri.dynamic)
    # before the pause it walks
    if a > 0.2:
        assert not np.allclose(m.part_transforms(a - 0.2), m.part_transforms(ti))


def test_camouflage_wears_crops_of_the_background_frames():
    if not (EVAL_BACKGROUND / "rgb.txt").is_file():
        pytest.skip(f"real data folder {EVAL_BACKGROUND} is absent")
    s = SyntheticSequence(SyntheticOptions(movers=["camouflage"], frames=30, seed=1000, background=str(EVAL_BACKGROUND)))
    c = s._composite
    assert s.photo_sources and len(s.photo_sources) == len(c.materials.photos)
    for (i, y0, y1, x0, x1), photo in zip(s.photo_sources, c.materials.photos):
        real = cv2.imread(str(EVAL_BACKGROUND / "rgb" / f"{c.names[i]}.png"))[:, :, ::-1]
        assert photo.shape == (y1 - y0, x1 - x0, 3) and photo.shape[0] > 20
        assert np.array_equal(np.round(photo * 255).astype(np.uint8), real[y0:y1, x0:x1])
    used = {int(x) for m in s.movers for x in np.unique(m.tris.material)}
    assert used & set(c.materials.photo_of)
    # in a synthetic room, the crops are views of the room itself
    r = SyntheticSequence(small(movers=["camouflage"], frames=20, seed=1001))
    assert r.photo_sources and all(p.shape[0] > 5 for p in r.materials.photos)


def test_close_large_covers_much_of_the_view_at_its_closest():
    s = SyntheticSequence(small(movers=["close_large"], frames=40, seed=1000))
    cover = [s.frame(i).gt_dynamic.mean() for i in range(0, 40, 2)]
    assert 0.35 < max(cover) <= 0.95
