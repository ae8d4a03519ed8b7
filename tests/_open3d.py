"""Whether Open3D repeats exactly on this CPU, for the tests that compare runs bit for bit."""

from __future__ import annotations

from functools import lru_cache

import numpy as np


@lru_cache(maxsize=1)
def open3d_repeats_exactly() -> bool:
    """Whether Open3D's RGB-D odometry, on one thread, gives the same pose for the same two frames
    wherever its buffers lie. On some CPUs (an AMD EPYC with AVX2 and no AVX-512) its kernels'
    sums depend on the buffers' addresses, and the pose differs in the eighth decimal from one
    allocation to the next: ``deterministic`` runs then repeat Open3D only to the last bits."""
    import open3d as o3d

    from semslam.config import SyntheticOptions
    from semslam.sim import SyntheticSequence

    seq = SyntheticSequence(SyntheticOptions(seed=2, frames=2, width=320, height=240, people=1))
    f0, f1 = seq.frame(0), seq.frame(1)
    od = o3d.t.pipelines.odometry
    K = o3d.core.Tensor(seq.intrinsics.K)
    crit = [od.OdometryConvergenceCriteria(n) for n in (10, 5, 3)]

    def rgbd(f):
        return o3d.t.geometry.RGBDImage(
            o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(f.rgb, np.float32) / 255.0)), o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(f.depth, np.float32)))
        )

    before = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        poses, keep, pair = [], [], None
        for i in range(8):
            keep.append(o3d.core.Tensor(np.zeros(1 + 7 * i, np.float32)))  # each pair of frames lands elsewhere in Open3D's heap ...
            pair = rgbd(f1), rgbd(f0)  # ... beside the last one, still held
            res = od.rgbd_odometry_multi_scale(*pair, K, o3d.core.Tensor(np.eye(4)), 1.0, 6.0, crit, od.Method.Hybrid)
            poses.append(res.transformation.numpy())
    finally:
        o3d.utility.set_max_threads(before)
    return all(np.array_equal(poses[0], p) for p in poses[1:])
