"""KISS-ICP backend: point-to-point ICP of the static depth points against a local voxel map.

KISS-ICP (Vizzo et al., RA-L 2023) is LiDAR odometry; here every depth frame
is lifted to a camera-frame point cloud (static pixels only, one point per
block of pixels) and registered with kiss-icp's own Python pipeline
(:class:`kiss_icp.kiss_icp.KissICP`), configured in code for indoor depth:
no deskewing (a depth image is a global-shutter snapshot), a short range
window, centimetre voxels and a small initial correspondence threshold.

ICP starts from the pipeline's mask-blind camera motion (``motion_prior``: the frame's LK
tracks with depth, :mod:`semslam.motion`, the guard's own estimate; the backend declares
``wants_motion``, so the pipeline tracks it in runs without the guard too) instead of
kiss-icp's constant-velocity guess; where that motion is unknown the guess is kiss-icp's.
In the synthetic rooms, whose walls let point-to-point ICP slide, the constant-velocity
guess left it 7-14 cm off on some sequences (tuning draws 0-7, 96 sequences of 40 frames:
mean ATE with ``none`` 1.61 cm, with ``lk_vibe_rgbd`` 1.49; from the tracks' motion 0.88 and
0.67; ``python benchmarks/bench_rejection.py --set tuning --draw K --odometry kiss_icp``).
The tables below were measured with the constant-velocity guess (``motion_prior: false``).

Where that motion is known, the pose is not ICP's as it is: it moves ``icp_gain`` (0.2) of the
way from the tracks' motion to ICP's pose, a complementary filter in which the tracks give each
step and the map pulls their drift back over a few frames. In the deep synthetic rooms the
tracks' step is about 1 mm off (photometric tracks with depth, PnP) where each of ICP's steps is
2-45 mm off (point-to-point on depth whose noise grows to centimetres at 4-8 m). With a person
carrying a box through one (tuning seed 21, 30 frames) ICP's pose alone has an ATE of 2.30 cm
with the true masks, worse than 0.81 with none, since the masked movers were the nearest
structure; with the gain 0.26 and 0.28 cm (``tests/test_backends.py``). ICP's own correction
still sizes its correspondence threshold (kiss-icp's adaptive threshold) and is logged per frame
(``kiss_icp_correction_m``), the pose check compares the poses this gives (``trial_pose``), and
where the motion is unknown the pose is ICP's. ATE in cm by ``icp_gain``
(``python benchmarks/bench_backends.py --scenes 7scenes,loop,synthetic,movers-none,movers-lk_vibe_rgbd,movers-oracle
--backends kiss_icp --people 6 --mover-distance 0.6,1.2 --set kiss_icp.icp_gain=G``, the loop
at 320x240 and with ``--loop-size 640x480``; the tuning draws: ``python
benchmarks/bench_rejection.py --set tuning --draw K --frames 40 --detectors
none,oracle,lk_vibe_rgbd --odometry kiss_icp``, the mean of 12 sequences with the default
detector, ``lk_vibe_rgbd``):

================================  ===========  ====  ===========  =============  ===========
``icp_gain``                      1            0.5   0.3          0.2 (default)  0.1
================================  ===========  ====  ===========  =============  ===========
7-Scenes (``none``)               1.04         1.05  1.02         1.01           0.98
synthetic loop 320x240            0.80         0.52  0.64         0.82 (0.52 *)  1.36
synthetic loop 640x480            0.44         -     -            0.30           0.42
default synthetic (``oracle``)    0.56         0.35  0.31         0.29           0.36
close composite ``none``          5.90         3.14  2.60         2.19           1.57
close composite ``lk_vibe_rgbd``  1.05         1.13  1.13         1.11           1.10
close composite ``oracle``        1.20         1.17  1.20         1.14           1.15
tuning draws 0 / 1                0.71 / 0.61  -     0.29 / 0.28  0.25 / 0.26    0.24 / 0.26
================================  ===========  ====  ===========  =============  ===========

Smaller gains trust the tracks more: best in the synthetic rooms and with close movers left in,
worst on the small loop, whose tracks run at 160x120 (the motion works at half the input size)
and are coarser. The gain is chosen on these scenes and the tuning draws only, for tracks 320
pixels across (a 640 px frame); for coarser tracks it grows (``semslam.geometry.motion_gain``:
a track's error is a fraction of its pixel, so the odds ``g / (1 - g)``, the tracks' variance
over ICP's, grow with the square of the pixel's size): 0.5 at 160 px (* the small loop with
it), 0.8 at 80.

The backend implements ``trial_pose`` (ICP against the local map, nothing committed), so the
pipeline's pose check (``guard.pose_check``) can compare the checked mask's pose with the
unmasked one; the alignment it chooses is not computed again, and the map still receives the
checked mask's points.

A block's point is the centroid of its static pixels on the surface of its
centre pixel (depth within ``block_tol``, 5 %, of the centre's), so the
depth noise of the 16 pixels of a 4x4 block is averaged before ICP; a block
across a depth edge averages only its centre's side. Depth noise grows with
the square of the distance (Kinect: about 1 cm at 2.5 m, 6 cm at 6 m), and
point-to-point ICP weighs every point alike: in the deep synthetic rooms one
pixel per block left kiss-icp at 1.3–1.9 cm where the same rooms' depth
without noise gave 0.5–0.7 cm. ATE in cm, the other options at their
defaults (``python benchmarks/bench_backends.py --scenes 7scenes,synthetic``,
with ``--set kiss_icp.block_tol=T`` for the other columns; the synthetic sequences with ``oracle``
masks, 60 frames of the default sequence and 90 of seeds 11 and 13
(``--scenes synthetic-11,synthetic-13 --synthetic-frames 90``); the loop
``--scenes loop --loop-size 640x480``; the close composite as in the
``convergence`` table below, ``--scenes movers-none,movers-oracle,movers-lk_vibe
--people 6 --mover-distance 0.6,1.2``):

==============================  ===========  ==============  ===========  ===========  ===========
``block_tol``                   0 (a pixel)  0.05 (default)  0.03         0.10         Open3D
==============================  ===========  ==============  ===========  ===========  ===========
7-Scenes                        0.98         0.98            1.02         1.07         0.71
default synthetic               1.85         0.83            0.86         0.92         0.20
synthetic seed 11 / 13          1.32 / 1.38  0.49 / 0.54     0.56 / 0.50  0.55 / 0.56  0.29 / 0.20
synthetic loop 640x480          1.38         0.53            -            -            0.31
close composite none / oracle   12.5 / 1.15  8.7 / 1.13      -            -            0.98 / 0.81
close composite lk_vibe         1.45         1.52            -            -            0.75
==============================  ===========  ==============  ===========  ===========  ===========

7-Scenes' real depth gains nothing measurable. The lifting reads every pixel
now, not one in 16 (1.3 ms per 640x480 frame instead of 0.16), but ICP
converges in fewer iterations on the smoother points: the backend takes 14 ms
of CPU per frame on seed 11 against 18, and 13.7 on 7-Scenes against 14.6. Larger blocks
(``stride`` 8) leave too few points (default synthetic 2.2 cm, the loop 2.9),
smaller ones (``stride`` 2, more points) average too little (1.2 / 0.9 cm), and
overlapping 8x8 windows on the 4x4 grid gain nothing consistent. Weighting the
registered subset towards near points instead (one pixel per block, sampled in
proportion to 1/sqrt(sigma) or 1/sigma of the noise model) made every synthetic
sequence worse (default 1.9 / 4.8 cm): the far walls are noisy, but they are
what constrains the pose in a deep room.

The sweeps below were measured before the block centroids, with one pixel per
block (``block_tol`` 0). With the centroids, one option changed at a time from
the defaults (``--set kiss_icp.OPTION=VALUE``; ATE cm; the scenes above, the
close composite with ``oracle``; backend CPU ms per frame on seed 11):

==========================  =========  ========  ========  ====  =========  ======
option                      synthetic  seed 11   7-Scenes  loop  composite  CPU ms
==========================  =========  ========  ========  ====  =========  ======
defaults                    0.83       0.49      0.98      0.53  1.13       14
``convergence`` 1e-4        0.83       0.51      1.03      0.54  1.17       24
``convergence`` 1e-3        1.46       0.49      1.05      0.49  1.16       11
``max_source_points`` 2500  0.73       0.49      1.01      0.52  1.15       18
``voxel_size`` 0.035        0.81       0.46      1.03      0.65  1.21       14
``map_every`` 3             0.82       0.60      1.02      0.62  1.17       14
``initial_threshold`` 0.03  0.86       0.52      1.04      0.52  1.13       14
``min_motion_th`` 0.002     0.83       0.49      1.00      0.52  1.13       15
``max_iterations`` 40       0.83       0.49      0.98      0.53  1.17       14
==========================  =========  ========  ========  ====  =========  ======

No change is better on every scene, so the options the earlier sweeps chose
are kept.

KISS-ICP's defaults are tuned for 100 m LiDAR scans (voxels of a hundredth
of the range, a 2 m initial threshold, 0.1 m minimum motion, 20 points per
voxel, deskewing) and drift badly on RGB-D. The defaults below were chosen by
measurement: ATE / RPE on the 100 frames of the shared 7-Scenes excerpt
(640x480, detector ``none``), changing one option at a time from the
defaults (``python benchmarks/bench_backends.py --tune``, with the defaults of the time; ms is the backend's
wall time per frame on a 2-core machine shared with other jobs, load ~20, so
only the ratios mean much):

=================================  ========  ==========  =========  =======
options                            ATE (cm)  RPE (cm/s)  end (cm)   ms
=================================  ========  ==========  =========  =======
defaults (below)                   1.00      1.94        3.4        269
KISS-ICP's LiDAR defaults          21.03     45.65       29.0       15
``voxel_size`` 0.02                1.30      1.74        5.1        810
``voxel_size`` 0.08                1.46      2.01        4.0        60
``max_points_per_voxel`` 20        1.36      2.31        0.3        684
``stride`` 2                       1.01      1.65        3.4        256
``stride`` 8                       1.67      2.75        4.6        152
``initial_threshold`` 0.5          1.00      2.03        3.3        214
``min_motion_th`` 0.1              1.02      1.97        3.6        214
``max_range`` 2.5                  0.97      1.81        5.1        104
=================================  ========  ==========  =========  =======

That sweep used ``max_range`` 4 m. Rooms deeper than that (the synthetic
rooms are 4–8 m) leave too little geometry in range: on the default synthetic
sequence (60 frames, ``oracle`` masks) ``max_range`` 4 m gives 23.5 cm ATE and
8 m gives 2.4 cm, while 7-Scenes goes from 1.00 to 1.06 cm. The default is 8 m.

The map's points per voxel matter most for speed: indoors the camera never
leaves ``max_range`` of its map, so every voxel fills up to the cap and ICP
slows down frame after frame (2 cm voxels with 20 points: ~1 s per frame
after 30 frames).
With the defaults the backend costs ~31 ms of CPU per 640x480 frame on one
thread (``threads: 1``, measured with ``time.process_time`` on the same
loaded machine), i.e. ~32 frames/s.

ICP's cost is iterations x registered points, and a deep room leaves many: on the
synthetic loop at 640x480 (8 m range) the frame's 6 cm voxelisation keeps ~7,800
points and registration took ~160 ms of CPU per frame. ``max_source_points``
registers an even subset of them (the map still receives every point). Measured with
the benchmark's ``run_backend`` (2-core machine shared with a training job, so the
times are high; 7-Scenes 100 frames, detector ``none``; synthetic loop 90 frames
640x480, ``oracle``):

====================  =================  =====================
max_source_points     7-Scenes ATE / ms  synthetic loop ATE / ms
====================  =================  =====================
0 (all)               1.06 cm / 27.6     1.15 cm / 90.4
3000                  1.06 cm / 27.5     1.34 cm / 56.7
2000                  1.05 cm / 27.8     1.54 cm / 42.5
1500 (default)        1.00 cm / 23.1     1.37 cm / 34.0
1200                  1.01 cm / 20.3     1.50 cm / 27.9
1000                  1.05 cm / 17.9     1.56 cm / 25.3
====================  =================  =====================

On an idle machine the loop at 640x480 takes 55 ms per frame with every point and
19 ms with 1,500 (``python benchmarks/bench_backends.py --scenes loop --loop-size
640x480 --backends kiss_icp``). On the default synthetic sequence (60 frames,
``semslam compare synthetic --detectors oracle --odometry kiss_icp --frames 60``) the cap
costs accuracy: ATE 2.4 cm with every point, 3.2 cm with 1,500.

ICP's convergence criterion sets how many of the 20 iterations a frame takes. KISS-ICP's
1e-4 spends them on updates far below the depth noise; 5e-4 (the default) takes about a
third less CPU for about the same accuracy, the synthetic loop excepted (below; backend CPU ms per
frame with ``max_source_points`` 1,500; 7-Scenes 100 frames, detector ``none``; the close
composite is 7-Scenes with 6 people walking 0.6-1.2 m ahead, ``semslam synth DIR --background
../shared/data/7scenes_000-099 --people 6 --mover-distance 0.6,1.2 --seed 1 --frames 100``;
the synthetic loop has 90 frames, ``oracle``; the default synthetic sequence is the benchmark
suite's export, 100 frames; all with ``map_every`` 1, below):

===========================  =================  =================  =================
ATE (cm)                     1e-4               5e-4 (default)     1e-3
===========================  =================  =================  =================
7-Scenes                     1.00 (27 ms CPU)   1.03 (18 ms)       1.04 (13 ms)
close composite, lk_vibe     1.57               1.54               1.61
close composite, oracle      1.24               1.31               1.38
synthetic loop 320x240       1.78 (39 ms)       1.69 (26 ms)       1.98 (18 ms)
synthetic loop 640x480       1.37 (40 ms)       1.46 (24 ms)       2.02 (18 ms)
default synthetic, oracle    5.64               4.38               -
default synthetic, lk_vibe   5.69               5.42               -
===========================  =================  =================  =================

The loop's figure is sensitive to the order of floating-point reductions: in
``benchmarks/bench_backends.py``, which runs the other backends first in the same process,
it reads 1.39 cm with 1e-4 and 1.88 cm with 5e-4 (150 frames alone: 1.45 and 1.78 cm).

The pixel stride is given for a 640 px wide image and scales with the width: at
320x240 a stride of 4 left ~4,800 points and KISS-ICP lost track on the synthetic
loop (ATE 14.8 cm); with the scaled stride (2) it keeps 1.8 cm.

``map_every`` adds only every n-th registered frame to the local map (kiss-icp adds every
frame); every frame is still registered against it. At 30 frames/s a neighbouring frame adds
little the map lacks, and fewer, older map points measured less drift (ATE cm, the options
above otherwise; seeds 11 and 13
are synthetic sequences no option was chosen on, 90 frames, ``oracle``,
``semslam run synthetic --seed S -n 90 -d oracle -o kiss_icp``):

===========================  ============  ============  =====  =====
ATE (cm)                     1             2 (default)   3      4
===========================  ============  ============  =====  =====
7-Scenes                     1.03          0.98          0.91   0.89
close composite, lk_vibe     1.54          1.52          1.59   1.49
default synthetic, oracle    4.38          3.66          2.66   2.16
default synthetic, lk_vibe   5.42          3.66          -      -
synthetic loop 320x240       1.88          1.31          1.54   1.85
synthetic loop 640x480       1.37          1.38          1.52   1.50
synthetic seed 11 / 13       1.68 / 2.26   1.32 / 1.38   -      -
===========================  ============  ============  =====  =====

2 is better than 1 on every row but the 640x480 loop (0.01 cm worse), where 3 and 4 lose
more; it also halves the map updates (3.2 ms each in the deep synthetic rooms).

Where depth alone leaves a direction unconstrained, no option helps. The default synthetic
sequence opens on a wall and the floor, its people masked out: two planes, along whose
intersection point-to-point ICP can slide. With ``oracle`` masks (``semslam run synthetic -n 60
-d oracle -o kiss_icp``) the first five steps move the camera 2.5 cm each along it where it
moves 0.7: 8 cm of error (APE) by frame 5 (ATE over the 60 frames 1.85 cm; Open3D's
photometric term, which sees the wall's texture, 0.2 cm). The smallest eigenvalue of the
static points' normal covariance (``sum(n n^T) / N``, normals of the 6 cm voxelised cloud)
measures it: 0.028 at that sequence's first frame, its weakest direction the camera's x axis,
against 0.26 by frame 30 and 0.25–0.28 on 7-Scenes. Taking such frames' steps from Open3D's
RGB-D odometry instead (an experiment, not kept: tiles' plane normals, area-weighted, below
0.06 / 0.12 / 0.2, which flagged 5 / 11 / 26 of the 60 frames) held the APE near 1 cm to frame
20, but the ATE only went 1.85 → 1.76 / 1.53 / 2.21 cm: from frame 20 on, with the eigenvalue
at 0.18–0.27 as on 7-Scenes, the APE still grows by about 5 cm, so the opening frames are only
part of the gap in these deep (4–8 m) rooms. That was with one pixel per block; with the block
centroids the later drift is what the depth noise made it, and the opening no longer matters:
giving kiss-icp the true steps of the first 15 frames leaves the default synthetic ATE at 0.73 cm
(0.83 without; 0.99 against 0.93 on the 120 frames of ``semslam run -o kiss_icp``, ``lk_vibe``).
What remains of the gap to Open3D there was not traced further (Open3D's odometry adds a
photometric term to a point-to-plane one; kiss-icp is point-to-point).
"""

from __future__ import annotations

import logging

import numpy as np
from numba import njit
from pydantic import Field

from semslam import ComponentOptions, PoseEstimate, hookimpl, pose_toward, tracked_prior, validate_options

log = logging.getLogger(__name__)


@njit(cache=True, nogil=True)
def _lift_in_range(depth, mask, stride, fx, fy, cx, cy, zmin, zmax, rmin, rmax, tol):
    """Camera-frame points, one per ``stride`` x ``stride`` block of pixels, in raster order.

    A block gives a point when its centre pixel is static with ``zmin < depth < zmax``
    (compared in float32, like ``backproject``); with ``tol`` 0 that pixel's point, otherwise the
    centroid of the block's lifted static pixels whose depth lies within ``tol`` times the centre's
    (the same surface: a block across a depth edge averages only its centre's side). The point is
    kept when its distance from the camera lies in ``(rmin, rmax)`` (kiss-icp's own range filter).
    """
    h, w = depth.shape
    out = np.empty((((h + stride - 1) // stride) * ((w + stride - 1) // stride), 3))
    n = 0
    half = stride // 2 if tol > 0 else 0
    for v0 in range(0, h, stride):
        for u0 in range(0, w, stride):
            vc = min(v0 + half, h - 1)
            uc = min(u0 + half, w - 1)
            d0 = depth[vc, uc]
            if not (d0 > zmin and d0 < zmax) or not mask[vc, uc]:  # NaN fails both tests
                continue
            if tol > 0:
                lo, hi = d0 - tol * d0, d0 + tol * d0
                su = sv = sz = 0.0
                m = 0
                for v in range(v0, min(v0 + stride, h)):
                    for u in range(u0, min(u0 + stride, w)):
                        d = depth[v, u]
                        if d >= lo and d <= hi and d > zmin and d < zmax and mask[v, u]:
                            su += u * d
                            sv += v * d
                            sz += d
                            m += 1
                z = sz / m
                x = (su / m - cx * z) / fx  # the mean of (u - cx) z / fx over the block's pixels
                y = (sv / m - cy * z) / fy
            else:
                z = np.float64(d0)
                x = (uc - cx) * z / fx
                y = (vc - cy) * z / fy
            r = np.sqrt(x * x + y * y + z * z)
            if r < rmax and r > rmin:
                out[n, 0] = x
                out[n, 1] = y
                out[n, 2] = z
                n += 1
    return out[:n]


class KissICPOptions(ComponentOptions):
    stride: int = Field(4, ge=1)  # one point per n x n block of pixels of a 640 px wide image (4: 640x480 -> <= 19200 points); scaled with the width (320x240: 2)
    block_tol: float = Field(0.05, ge=0)  # a block's point is the centroid of its pixels within this fraction of its centre pixel's depth (depth noise averaged out); 0: the centre pixel alone
    voxel_size: float = Field(0.04, gt=0)  # metres; kiss-icp map voxel (registration uses 1.5x, the map 0.5x of it)
    max_points_per_voxel: int = Field(1, ge=1)  # points kept per map voxel (indoor the map never leaves the range: more only slows ICP)
    min_range: float = Field(0.2, ge=0)  # metres; nearer depth is ignored
    max_range: float = Field(8.0, gt=0)  # metres; farther depth is ignored, and map points beyond it are dropped
    initial_threshold: float = Field(0.05, gt=0)  # metres; correspondence threshold until motion statistics exist
    min_motion_th: float = Field(0.005, ge=0)  # metres; frames moving less do not update the adaptive threshold
    fixed_threshold: float | None = Field(None, gt=0)  # metres; set to switch the adaptive threshold off
    max_iterations: int = Field(20, ge=1)  # ICP iterations per frame
    convergence: float = Field(5e-4, gt=0)  # ICP stops when the update is below this (kiss-icp's own default: 1e-4)
    threads: int = Field(0, ge=0)  # registration threads (0: all cores)
    min_points: int = Field(300, ge=3)  # fewer static points: coast on the constant-velocity model (tracking failure)
    max_step_m: float = Field(0.25, gt=0)  # a frame-to-frame jump larger than this counts as a failure and is rejected
    motion_prior: bool = True  # start ICP from the pipeline's mask-blind camera motion (the guard's tracks, ctx.motion) when it is known, instead of the constant-velocity guess
    max_source_points: int = Field(1500, ge=0)  # register at most this many of the frame's voxelised points (an even subset; 0: all)
    map_every: int = Field(2, ge=1)  # add every n-th registered frame to the local map (kiss-icp: 1); registration still runs on every frame
    icp_gain: float = Field(0.2, gt=0, le=1)  # with the mask-blind motion known, the pose moves this part of the way from it to ICP's (1: ICP's; 640 px frames, more for smaller: motion_gain)


class KissICPOdometry:
    """KISS-ICP point-to-map ICP of the static depth points (kiss-icp's pipeline, configured for indoor RGB-D)."""

    name = "kiss_icp"
    Config = KissICPOptions

    def __init__(self, options: dict) -> None:
        self.cfg = validate_options(KissICPOptions, options, self.name)
        if self.cfg.max_range <= self.cfg.min_range:
            from semslam import ConfigError

            raise ConfigError(f"component {self.name!r}: max_range ({self.cfg.max_range}) must exceed min_range ({self.cfg.min_range})")
        self.wants_motion = self.cfg.motion_prior  # the pipeline tracks the mask-blind motion for it even without the guard
        self._kiss = None
        self._origin = None  # world pose of the first frame (kiss-icp's frame 0)
        self._since_map = 0  # registered frames since the last one added to the local map
        self._trials: list[tuple] = []  # this frame's trial_pose results: (frame index, static mask, points, alignment)

    def kiss_config(self):
        """The :class:`kiss_icp.config.KISSConfig` these options stand for."""
        from kiss_icp.config import KISSConfig
        from kiss_icp.config.config import AdaptiveThresholdConfig, DataConfig, MappingConfig, RegistrationConfig

        c = self.cfg
        return KISSConfig(
            out_dir="",
            data=DataConfig(max_range=c.max_range, min_range=c.min_range, deskew=False),
            mapping=MappingConfig(voxel_size=c.voxel_size, max_points_per_voxel=c.max_points_per_voxel),
            registration=RegistrationConfig(max_num_iterations=c.max_iterations, convergence_criterion=c.convergence, max_num_threads=c.threads),
            adaptive_threshold=AdaptiveThresholdConfig(fixed_threshold=c.fixed_threshold, initial_threshold=c.initial_threshold, min_motion_th=c.min_motion_th),
        )

    def points(self, frame, static_mask) -> np.ndarray:
        """Camera-frame points (N, 3), one per static, in-range block of ``stride`` x ``stride``
        pixels (the block's centroid, ``block_tol``), with the range filter of kiss-icp's
        preprocessing (distance within the range; no deskewing), lifted and filtered in one
        compiled pass."""
        stride = max(1, round(self.cfg.stride * frame.depth.shape[1] / 640))  # the same point density at any image size
        k, c = frame.intrinsics, self.cfg
        mask = np.ones(frame.depth.shape, np.bool_) if static_mask is None else np.ascontiguousarray(static_mask, np.bool_)
        return _lift_in_range(
            np.ascontiguousarray(frame.depth, np.float32),
            mask,
            stride,
            float(k.fx),
            float(k.fy),
            float(k.cx),
            float(k.cy),
            np.float32(c.min_range),
            np.float32(c.max_range),
            float(c.min_range),
            float(c.max_range),
            float(c.block_tol),
        )

    def _prior(self, ctx, frame) -> tuple[np.ndarray | None, float]:
        """The frame-to-frame motion ICP starts from (``motion_prior``; None: constant velocity)
        and the gain towards ICP's pose for it (``icp_gain`` at the tracks' resolution)."""
        return tracked_prior(ctx, frame, self.cfg.icp_gain, self.cfg.motion_prior)

    def trial_pose(self, frame, static_mask, ctx) -> np.ndarray | None:
        """The world pose :meth:`semslam_estimate_pose` would return for ``static_mask``, the map
        and motion model unchanged (the pipeline's pose check, ``guard.pose_check``); None before
        the first frame or with too few static points. The alignment is kept: the same mask
        given to :meth:`semslam_estimate_pose` next is not registered again."""
        if self._kiss is None or self._kiss.local_map.empty():
            return None
        if self._trials and self._trials[0][0] != frame.index:
            self._trials = []
        pts = self.points(frame, static_mask)
        if len(pts) < self.cfg.min_points:
            return None
        aligned = self._align(pts, *self._prior(ctx, frame))
        self._trials.append((frame.index, static_mask, pts, aligned))
        return self._origin @ aligned[1]

    @hookimpl
    def semslam_estimate_pose(self, frame, static_mask, ctx):
        from kiss_icp.kiss_icp import KissICP

        chosen = getattr(ctx, "pose_mask", None)  # the pose check took another mask's pose
        want = static_mask if chosen is None else chosen
        trials = {id(t[1]): t for t in self._trials if t[0] == frame.index}
        self._trials = []
        tried = trials.get(id(want))
        pts = tried[2] if tried is not None else self.points(frame, want)
        aligned = tried[3] if tried is not None else None
        mapped = trials.get(id(static_mask)) if chosen is not None else None
        if aligned is not None and mapped is not None:  # that pose, and the checked mask's points for the map
            aligned = (aligned[0], aligned[1], mapped[3][2], aligned[3])
        if self._kiss is None:
            self._kiss = KissICP(self.kiss_config())
            self._origin = frame.gt_pose.copy() if frame.gt_pose is not None else np.eye(4)
        k = self._kiss
        ok = len(pts) >= self.cfg.min_points
        if ok:
            ok, step, correction = self._register(pts, *self._prior(ctx, frame), aligned)
            if not ok:
                log.warning("kiss_icp: implausible step of %.2f m at frame %s; coasting on the motion model", step, frame.stamp_name)
        else:
            log.warning("kiss_icp: only %d static points at frame %s (need %d); coasting on the motion model", len(pts), frame.stamp_name, self.cfg.min_points)
        if not ok:
            k.last_pose = k.last_pose @ k.last_delta
        pose = self._origin @ k.last_pose
        ctx.metrics["kiss_icp_points"] = float(len(pts))
        if ok:  # how far ICP's pose lay from where it started (the tracks' motion, or constant velocity)
            ctx.metrics["kiss_icp_correction_m"] = correction
        return PoseEstimate(frame.timestamp, pose, self.name, ok, {"points": int(len(pts))})

    def _align(self, pts: np.ndarray, delta: np.ndarray | None, gain: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """ICP of ``pts`` against the local map (kiss-icp's pose frame), nothing changed: the
        initial guess, the pose (the guess moved ``gain`` of the way to ICP's: ICP's for 1), the
        voxelised frame the map would receive and ICP's own pose.

        :param delta: the frame-to-frame motion to start from (``T_prev_cur``; None: the last one, constant velocity).
        :param gain: from :meth:`_prior`, below 1 only with a known ``delta``."""
        k = self._kiss
        source, frame_down = k.voxelize(pts)  # pts are kiss-icp's preprocessed frame already (points())
        cap = self.cfg.max_source_points
        if cap and len(source) > cap:  # ICP's cost is iterations x points: an even subset of a deep room's points
            source = source[np.linspace(0, len(source) - 1, cap).astype(np.int64)]
        sigma = k.adaptive_threshold.get_threshold()
        guess = k.last_pose @ (k.last_delta if delta is None else delta)
        if k.local_map.empty():
            return guess, guess, frame_down, guess
        icp = k.registration.align_points_to_map(points=source, voxel_map=k.local_map, initial_guess=guess, max_correspondance_distance=3 * sigma, kernel=sigma)
        pose = pose_toward(guess, icp, gain) if np.all(np.isfinite(icp)) else icp
        return guess, pose, frame_down, icp

    def _register(self, pts: np.ndarray, delta: np.ndarray | None = None, gain: float = 1.0, aligned: tuple | None = None) -> tuple[bool, float, float]:
        """One step of :meth:`KissICP.register_frame`, with the map update gated on a plausible result:
        whether it was taken, the length of its step and ICP's correction of the initial guess (translation, metres; 0 where not taken).

        :param delta: the frame-to-frame motion to start from (``T_prev_cur``; default: the last one, constant velocity).
        :param gain: the part of the way from the guess to ICP's pose (:meth:`_align`).
        :param aligned: :meth:`_align`'s result for these points, when a trial computed it."""
        k = self._kiss
        guess, new_pose, frame_down, icp = aligned if aligned is not None else self._align(pts, delta, gain)
        step = np.linalg.inv(k.last_pose) @ new_pose
        jump = float(np.linalg.norm(step[:3, 3]))
        if not np.all(np.isfinite(new_pose)) or jump > self.cfg.max_step_m:
            return False, jump, 0.0
        correction = np.linalg.inv(guess) @ icp
        k.adaptive_threshold.update_model_deviation(correction)  # ICP's own correction sizes its correspondence threshold
        self._since_map += 1
        if k.local_map.empty() or self._since_map >= self.cfg.map_every:
            k.local_map.update(frame_down, new_pose)
            self._since_map = 0
        k.last_delta = step
        k.last_pose = new_pose
        return True, jump, float(np.linalg.norm(correction[:3, 3]))


@hookimpl
def semslam_register_odometry():
    return [KissICPOdometry]
