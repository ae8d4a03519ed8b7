"""The recorder's own Arrow columns against rerun's conversions of the same values."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import rerun as rr

import semslam.recording as R


def _by_descriptor(cols) -> dict[str, pa.Array]:
    return {str(c.component_descriptor()): c.as_arrow_array() for c in cols}


def _same(mine, ref) -> None:
    mine, ref = _by_descriptor(mine), _by_descriptor(ref)
    assert sorted(mine) == sorted(ref)
    for k in mine:
        assert mine[k].type == ref[k].type, k
        assert mine[k].to_pylist() == ref[k].to_pylist(), k


def test_transform_columns_match_reruns():
    rng = np.random.default_rng(1)
    Ts = np.tile(np.eye(4), (4, 1, 1))
    for T in Ts:
        T[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        T[:3, 3] = rng.normal(size=3)
    _same(R._columns("transform", list(Ts)), rr.Transform3D.columns(translation=Ts[:, :3, 3], mat3x3=Ts[:, :3, :3]))


def test_image_columns_match_reruns():
    depth = [np.arange(12, dtype=np.uint16).reshape(3, 4) * k for k in (1, 7)]
    _same(R._columns("depth", depth), rr.DepthImage.columns(buffer=R._blob_column(depth), format=R._formats(depth), meter=[1000.0] * 2))
    masks = [np.eye(3, 5, k, dtype=np.uint8) for k in range(3)] + [np.ones((2, 2), np.uint8)]  # a row of another size
    _same(R._columns("mask", masks), rr.SegmentationImage.columns(buffer=[m.reshape(-1) for m in masks], format=[rr.components.ImageFormat(width=m.shape[1], height=m.shape[0], channel_datatype="U8") for m in masks]))
    slab = np.stack(masks[:3])
    _same(R._columns("mask", list(slab), slab), R._columns("mask", masks[:3]))


def test_shape_columns_match_reruns():
    pts = [np.arange(6, dtype=np.float32).reshape(3, 2), np.zeros((0, 2), np.float32), np.ones((1, 2), np.float32)]
    colors = [(10, 20, 30), None, [(1, 2, 3)]]
    rows = [R._shape_row("points2d", {"xy": p, "colors": c, "radii": 1.5}) for p, c in zip(pts, colors)]
    ref = list(rr.Points2D.columns(positions=np.concatenate(pts)).partition([3, 0, 1]))
    ref += list(rr.Points2D.columns(colors=[(10, 20, 30), (1, 2, 3)]).partition([1, 0, 1]))
    ref += list(rr.Points2D.columns(radii=[1.5] * 3).partition([1, 1, 1]))
    _same(R._columns("points2d", rows), ref)
    strips = [[np.zeros((2, 2)), np.ones((3, 2))], np.arange(8, dtype=np.float32).reshape(2, 2, 2)]
    rows = [R._shape_row("lines2d", {"strips": s}) for s in strips]
    ref = rr.LineStrips2D.columns(strips=[np.zeros((2, 2)), np.ones((3, 2)), *np.arange(8, dtype=np.float32).reshape(2, 2, 2)]).partition([2, 2])
    _same(R._columns("lines2d", rows), ref)


def test_scalar_column_matches_reruns():
    vals = [1.0, 2.5, -3.0]
    _same([R._column(rr.Scalars.descriptor_scalars(), pa.array(np.asarray(vals)))], rr.Scalars.columns(scalars=vals))


def test_encoded_image_columns_match_reruns():
    blobs = [b"\xff\xd8abc", b"", b"\xff\xd8" + bytes(range(256))]
    _same(R._columns("jpeg", blobs), rr.EncodedImage.columns(blob=blobs, media_type=["image/jpeg"] * 3))
