"""The edge snap (semslam.refine): the checked mask's outline moved onto the depth edges."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from semslam.config import RefineOptions, RunConfig
from semslam.pipeline import dilate
from semslam.refine import snap_to_depth


def _f1(m: np.ndarray, g: np.ndarray) -> float:
    tp = int((m & g).sum())
    return 2 * tp / (2 * tp + int((m & ~g).sum()) + int((g & ~m).sum()))


def _scene(h: int = 240, w: int = 320):
    """A wall at 3.2 m; a mover (a head and a body at 1.6-1.7 m, two legs at 1.8 m); behind
    its legs, from row 150 down, a low cabinet front at the legs' own depth."""
    rows = np.arange(h, dtype=np.float32)[:, None] * np.ones((1, w), np.float32)
    z = np.where(rows >= 150, 1.8, 3.2).astype(np.float32)
    body = np.zeros((h, w), np.uint8)
    cv2.ellipse(body, (160, 70), (14, 17), 0, 0, 360, 1, -1)
    cv2.rectangle(body, (138, 86), (182, 150), 1, -1)
    cv2.rectangle(body, (142, 150), (156, 195), 1, -1)
    cv2.rectangle(body, (166, 150), (180, 195), 1, -1)
    true = body.astype(bool)
    mover = np.where(rows < 150, 1.6 + (rows - 53) * 0.001, 1.8)
    return np.where(true, mover, z).astype(np.float32), true


def _blocky(true: np.ndarray, f: int = 4, grow: int = 2, shift: int = 1) -> np.ndarray:
    """The mask as a detector working at 1/f of the size draws it: downscaled, upscaled,
    grown and a pixel off."""
    h, w = true.shape
    small = cv2.resize(true.astype(np.uint8), (w // f, h // f), interpolation=cv2.INTER_AREA)
    m = cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)
    m = cv2.dilate(m, np.ones((2 * grow + 1,) * 2, np.uint8))
    return np.roll(m.astype(bool), shift, axis=1)


def test_the_snap_moves_a_blocky_outline_onto_the_movers_depth_edge():
    z, true = _scene()
    proposed = _blocky(true, shift=2)
    opt = RefineOptions()
    s = snap_to_depth(proposed, z, opt)
    assert _f1(proposed, true) < 0.89 and _f1(s.mask, true) > 0.92  # the legs in front of the cabinet keep their blocky outline (below)
    # above the legs (head and body against the wall) the outline lands on the mover's
    assert _f1(proposed[:150], true[:150]) < 0.91 and _f1(s.mask[:150], true[:150]) > 0.98
    # it added and took out pixels, each counted, and only within band_px of the outline drawn
    assert s.added is not None and s.added.any() and s.removed.any()
    assert np.array_equal(s.mask, (proposed | s.added) & ~s.removed)
    changed = s.added | s.removed
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * opt.band_px + 1,) * 2)
    band = (cv2.dilate(proposed.astype(np.uint8), k) > 0) & ~(cv2.erode(proposed.astype(np.uint8), k) > 0)
    assert not (changed & ~band).any()
    # so what it adds lies inside the mask as the pipeline grows it for the odometry (fusion.dilate_px >= band_px)
    assert not (s.added & ~dilate(proposed, RunConfig().fusion.dilate_px)).any()
    # a mask drawn too large by more than the band keeps what lies beyond the band
    fat = cv2.dilate(true.astype(np.uint8), np.ones((21, 21), np.uint8)) > 0
    s_fat = snap_to_depth(fat, z, opt).mask
    assert (s_fat & ~true).sum() > 0.5 * (fat & ~true).sum()


def test_the_snap_leaves_the_outline_where_depth_cannot_tell_the_sides_apart():
    z, true = _scene()
    proposed = _blocky(true)
    opt = RefineOptions()
    s = snap_to_depth(proposed, z, opt).mask
    # where the legs stand in front of the cabinet at its depth, the outline stays as drawn
    contact = slice(165, 240)
    assert np.array_equal(s[contact], proposed[contact])
    # without valid depth, or with the band at 0, or without depth, nothing moves
    for depth, o in ((np.zeros_like(z), opt), (np.full_like(z, np.nan), opt), (z, RefineOptions(band_px=0)), (None, opt)):
        r = snap_to_depth(proposed, depth, o)
        assert r.mask is proposed and r.added is None and r.removed is None
    # an empty mask stays empty; a depth image of another size is refused, naming both shapes
    assert not snap_to_depth(np.zeros_like(true), z, opt).mask.any()
    with pytest.raises(ValueError, match=r"\(120, 160\).*\(240, 320\)"):
        snap_to_depth(proposed, z[::2, ::2], opt)


def test_the_pipeline_snaps_the_checked_mask_and_counts_it(tmp_path):
    """On a synthetic run with ground truth the snapped mask scores higher than the unsnapped
    one (the same detectors and guard, ``refine.band_px: 0``) while the odometry gets the same
    pixels; the snap's pixels are counted per frame and in metrics.json, and logged under
    world/camera/image/refine. An exact mask (oracle) is never snapped."""
    from semslam import runner
    from semslam.recording import read_entities

    base = dict(
        source="synthetic",
        detectors=["lk_vibe_rgbd"],
        odometry="kiss_icp",  # Open3D's odometry depends on its buffers' addresses on some CPUs (tests/_open3d.py)
        writers=[],
        source_options={"frames": 10},
        synthetic={"width": 320, "height": 240},
        recording={"intermediates_every": 1},
        deterministic=True,
    )
    on = runner.run(RunConfig(**base, out=str(tmp_path / "on")))
    off = runner.run(RunConfig(**{**base, "recording": {"enabled": False}}, out=str(tmp_path / "off"), refine={"band_px": 0}))
    r = on.metrics["refine"]
    assert r["frames"] == 10 and r["added"] + r["removed"] > 0 and "refine" not in off.metrics
    rows = [json.loads(line) for line in (tmp_path / "on" / "per_frame.jsonl").read_text().splitlines()]
    assert sum(x["metrics"]["refine/added"] for x in rows) == r["added"]
    assert on.metrics["mask_f1"] > off.metrics["mask_f1"]
    # the odometry rejected the same pixels either way (the checked mask grown by fusion.dilate_px)
    assert math.isclose(on.metrics["ate_rmse_m"], off.metrics["ate_rmse_m"], rel_tol=1e-9)  # the two runs' ATE differ in the 16th digit
    assert "refine" in on.metrics["stage_ms_per_frame"]
    ents = set(read_entities(on.out_dir / "recording.rrd"))
    assert {"world/camera/image/refine/added", "world/camera/image/refine/removed"} <= ents
    oracle = runner.run(RunConfig(**{**base, "recording": {"enabled": False}, "detectors": ["oracle"]}, out=str(tmp_path / "oracle")))
    assert "refine" not in oracle.metrics and oracle.metrics["mask_f1"] == 1.0
