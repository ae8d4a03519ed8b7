"""Whether Open3D repeats exactly on this CPU, for the tests that compare runs bit for bit."""

from __future__ import annotations

from functools import lru_cache

import numpy as np


@lru_cache(maxsize=1)
def open3d_repeats_exactly() -> bool:
    """Whether Open3D's RGB-D odometry, on one thread, gives the same pose for the same two frames
    wherever its buffers lie (256 placements, stopping at the first that differs). On some CPUs
    (an AMD EPYC with AVX2 and no AVX-512) its kernels' sums depend on the buffers' addresses,
    and the pose differs in the eighth decimal from one allocation to the next: ``deterministic``
    runs then repeat Open3D only to the last bits. A few placements can all sum alike, so the
    tests ask only once their own runs came out apart, and then try many."""
    import open3d as o3d

    from semslam.config import SyntheticOptions
    from semslam.sim import SyntheticSequence

    seq = SyntheticSequence(SyntheticOptions(seed=2, frames=2, width=320, height=240, people=1))
    f0, f1 = seq.frame(0), seq.frame(1)
    od = o3d.t.pipelines.odometry
    K = o3d.core.Tensor(seq.intrinsics.K)
    crit = [od.OdometryConvergenceCriteria(n) for n in (10, 5, 3)]

    def image(a, offset):  # the pixels ``offset`` floats into a buffer of their own, so that they start at 16 alignments
        a = np.ascontiguousarray(a, np.float32)
        flat = o3d.core.Tensor(np.zeros(a.size + 16, np.float32))
        view = flat[offset : offset + a.size]
        view[:] = o3d.core.Tensor(a.ravel())
        return o3d.t.geometry.Image(view.reshape(a.shape))

    def rgbd(f, offset):
        return o3d.t.geometry.RGBDImage(image(f.rgb / 255.0, offset), image(f.depth, offset))

    before = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        poses, keep, pair = [], [], None
        for i in range(256):
            keep.append(o3d.core.Tensor(np.zeros(1 + 7 * i + (i % 4) * 40_000, np.float32)))  # each pair of frames, and Open3D's own buffers, land elsewhere in the heap ...
            pair = rgbd(f1, i % 16), rgbd(f0, (i * 5) % 16)  # ... beside the last one, still held
            res = od.rgbd_odometry_multi_scale(*pair, K, o3d.core.Tensor(np.eye(4)), 1.0, 6.0, crit, od.Method.Hybrid)
            poses.append(res.transformation.numpy())
            if not np.array_equal(poses[0], poses[-1]):
                break
    finally:
        o3d.utility.set_max_threads(before)
    return np.array_equal(poses[0], poses[-1])
