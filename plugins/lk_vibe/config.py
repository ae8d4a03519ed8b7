"""Options of the lk_vibe detectors: one pydantic model per stage, one comment per field.

ViBe values are those of Barnich & Van Droogenbroeck (2011); ViBe+ values are those of
Van Droogenbroeck & Paquot (2012) as used by public ports. Fields marked "chosen" have
no published value and were set on the project's synthetic sequences.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ViBeConfig(_Model):
    """Plain ViBe (no ViBe+ extensions)."""

    n_samples: int = Field(20, ge=2, le=64)  # N: background samples kept per pixel
    min_matches: int = Field(2, ge=1)  # #min: samples within the radius for a background verdict
    radius: float = Field(20.0, gt=0, le=255)  # R: matching radius on grey levels
    color: bool = True  # match in RGB with an L1 distance (else on grey levels)
    color_factor: float = Field(4.5, gt=0)  # colour L1 radius = color_factor * R
    subsampling: int = Field(16, ge=1)  # phi: a background pixel updates its model with probability 1/phi
    diffusion: bool = True  # also push the pixel value into a random 8-neighbour's model (prob. 1/phi)
    random_pages: int = Field(32, ge=1)  # precomputed random update patterns (no per-pixel RNG per frame)


class ViBePlusConfig(ViBeConfig):
    """ViBe+ : ViBe with the extensions of Van Droogenbroeck & Paquot (2012)."""

    subsampling: int = Field(5, ge=1)  # phi: ViBe+ updates faster than ViBe (16)
    update_fill_holes: int = Field(50, ge=0)  # updating mask: fill foreground holes of at most this many px
    seg_fill_holes: int = Field(20, ge=0)  # segmentation mask: fill holes of at most this many px
    seg_min_blob: int = Field(10, ge=0)  # segmentation mask: drop foreground blobs smaller than this (px)
    adaptive: bool = True  # adapt R per pixel to the spread of its samples
    adaptive_factor: float = Field(0.5, gt=0)  # R = adaptive_factor * sigma(samples) ...
    radius_min: float = Field(20.0, gt=0)  # ... clamped to [radius_min, radius_max]
    radius_max: float = Field(40.0, gt=0)
    adapt_every: int = Field(8, ge=1)  # recompute the sample spread every n frames (chosen; the model moves slowly)
    color_distortion: bool = True  # also require a small colour distortion to the mean of the matched samples
    color_distortion_max: float = Field(20.0, gt=0)  # colour distortion limit in grey levels (chosen)
    inhibit_gradient: float | None = Field(50.0, ge=0)  # no diffusion from background-border pixels with gradient above this
    blink_up: int = Field(15, ge=0)  # blinking level added when a pixel's updating state flips
    blink_down: int = Field(1, ge=0)  # blinking level removed when it does not
    blink_cap: int = Field(150, ge=1)  # blinking level cap
    blink_max: int = Field(30, ge=0)  # pixels blinking above this level are excluded from updating


class MotionConfig(_Model):
    """Global (camera-induced) motion from sparse pyramidal Lucas-Kanade flow."""

    grid_cols: int = Field(16, ge=1)  # corners are picked per grid cell (spread over the image) ...
    grid_rows: int = Field(12, ge=1)
    per_cell: int = Field(1, ge=1)  # ... the strongest Shi-Tomasi corners of each cell
    quality: float = Field(0.01, gt=0, lt=1)  # Shi-Tomasi: reject corners weaker than quality * strongest
    block_size: int = Field(3, ge=3)  # Shi-Tomasi neighbourhood (px)
    win_size: int = Field(11, ge=5)  # LK window (px, at the processing resolution)
    max_level: int = Field(2, ge=0)  # LK pyramid levels above the base (2: up to ~20 px per frame)
    lk_iterations: int = Field(20, ge=1)  # LK iterations per level (or until the step is below 0.03 px)
    corner_downscale: bool = True  # rank corners on a half-size image (4x cheaper; LK then works at full size)
    fb_max_px: float = Field(1.0, gt=0)  # forward-backward check: keep tracks that return within this (px)
    method: str = Field("ransac", pattern="^(ransac|usac|lmeds)$")  # robust homography estimator
    ransac_px: float = Field(0.75, gt=0)  # homography inlier threshold (px, processing resolution)
    min_tracks: int = Field(12, ge=4)  # fewer good tracks: motion unknown, the background model restarts
    depth_fit: bool = True  # fit on the far half of the tracks when depth is valid (background, less parallax)
    parallax_check: bool = True  # with depth, homography outliers consistent with the rigid camera motion are static
    pnp_px: float = Field(2.0, gt=0)  # reprojection threshold of that rigid-motion check (px, processing resolution)
    outlier_px: float = Field(2.5, gt=0)  # a track this far from the global motion is moving (px, processing resolution)


class LKViBeConfig(_Model):
    """The lk_vibe detector: LK global-motion compensation + ViBe+ (Algorithm 1 of the seed paper),
    on colour alone. The depth options below take effect with ``use_depth`` (``lk_vibe_rgbd``)."""

    use_depth: bool = False  # the RGB-D extensions (depth-fitted motion, parallax check, depth veto, depth growing, static cut); Algorithm 1 uses colour alone
    process_scale: float = Field(0.5, gt=0, le=1)  # work at this fraction of the input size (0.5: 640x480 -> 320x240), mask upsampled back
    static_flow_px: float = Field(0.5, ge=0)  # Algorithm 1: below this accumulated motion (input px) the frame is used directly, unwarped
    rebase_px: float = Field(8.0, ge=0)  # re-anchor the model on the current frame past this accumulated motion (processing px)
    rewarp_px: float = Field(8.0, ge=0)  # full model re-warp when rotation/zoom leaves this much after the integer shift (processing px)
    outlier_radius_px: int = Field(6, ge=0)  # moving tracks mark foreground within this radius (processing px)
    depth_veto: bool = True  # with depth: drop foreground blobs that the rigid camera motion explains (parallax)
    veto_diff: float = Field(40.0, gt=0)  # a pixel is explained when the depth-reprojected previous colour is this close (L1 over RGB; chosen)
    veto_fraction: float = Field(0.6, gt=0, le=1)  # ... and a blob is dropped when this fraction of its pixels is explained (chosen)
    veto_gap: int = Field(5, ge=1)  # compare with the frame this many frames back (movers have moved on; chosen)
    change_window: int = Field(5, ge=1)  # depth change test: past depth minimum over this window (px; static edges under pose error; chosen)
    change_abs_m: float = Field(0.05, ge=0)  # ... a depth change must exceed change_abs_m + change_rel * depth (chosen)
    change_rel: float = Field(0.03, ge=0)
    depth_grow: bool = True  # with depth and the rigid motion: the mask is the depth-connected regions around the moving evidence (depth change, moving tracks)
    grow_abs_m: float = Field(0.02, ge=0)  # regions break at depth steps above grow_abs_m + grow_rel * depth between neighbours (chosen)
    grow_rel: float = Field(0.02, ge=0)
    grow_min_seeds: float = Field(0.0003, ge=0, lt=1)  # a region needs seeds on this fraction of the image (0.0003: 23 px at 320x240; real depth noise seeds a few px; chosen)
    grow_radius_m: float = Field(0.0, ge=0)  # grow at most about this far (3D) from the nearest seed (m; 0: whole regions; chosen)
    grow_vibe_px: int = Field(0, ge=0)  # grown pixels must lie within this distance of the (vetoed) ViBe+ mask (processing px; 0: off; see README)
    grow_support: float = Field(0.0, ge=0, le=1)  # a region needs ViBe+ foreground on this fraction of it (0: off; chosen)
    grow_cut_static: bool = True  # take surfaces that the frame veto_gap back confirms (same depth through the rigid motion, within static_abs_m + static_rel * depth) or did not see (outside its view) out of the growing connectivity: a mover touching a table no longer takes the table (chosen)
    static_abs_m: float = Field(0.02, ge=0)  # ... the confirmation tolerance (chosen)
    static_rel: float = Field(0.01, ge=0)
    grow_left: bool = True  # with depth and the rigid motion: also seed the depth-connected region beside the place a past surface left (seen beyond now), cut where depth and colour confirm it static: a mover sliding out of the view, whose leading edge is gone (chosen on the tuning set)
    left_px: int = Field(6, ge=1)  # ... the region's pixels this close to where the surface left (processing px), at its depth (reaches past the change_window rim; chosen)
    grow_restore_px: int = Field(4, ge=0)  # cut regions grow back this far into their uncut region (a mover's parts overlapping its own past; chosen)
    grow_dilate: int = Field(5, ge=1)  # dilate the grown mask by this kernel (px; 1: none; chosen)
    grow_max_frac: float = Field(0.3, gt=0, le=1)  # regions larger than this fraction of the image are structure, not a mover (chosen)
    run_vibe: str = Field(
        "auto", pattern="^(auto|always)$"
    )  # auto: skip ViBe+ on frames where depth growing alone makes the mask (its verdicts would be dropped); always: run it every frame (its masks in the recording)
    warmup_frames: int = Field(0, ge=0)  # report an empty mask for the first n frames while the model settles
    seed: int = 0  # seed of the ViBe random tables (runs are deterministic)
    motion: MotionConfig = Field(default_factory=MotionConfig)
    vibe: ViBePlusConfig = Field(default_factory=ViBePlusConfig)


class LKViBeRGBDConfig(LKViBeConfig):
    """The lk_vibe_rgbd detector: Algorithm 1 with the project's RGB-D extensions switched on."""

    use_depth: bool = True
    shared_motion: bool = True  # take the tracks and the rigid camera motion from the pipeline's mask-blind motion (semslam.motion, ctx.motion) when it has one, instead of tracking the frame a second time; its own LK + PnP otherwise
    left_window_noise: bool = True  # with the shared motion: the depth window of the test for surfaces that left (grow_left) grows with its noise scale (CameraMotion.noise_scale, guard.noise_ref_px), to the nearest odd size: a sensor whose colour and depth disagree more on a faster camera shows more static depth edges as left; the test for depth that moved in keeps change_window (widened too, it lost the slow movers of the tuning set's box_pause)


class PlainViBeConfig(_Model):
    """Plain ViBe on the raw frames, no motion compensation (a baseline)."""

    process_scale: float = Field(0.5, gt=0, le=1)  # work at this fraction of the input size, mask upsampled back
    seed: int = 0  # seed of the ViBe random tables
    vibe: ViBeConfig = Field(default_factory=ViBeConfig)


class MOG2Config(_Model):
    """OpenCV's Gaussian-mixture background subtractor (Zivkovic), a baseline."""

    process_scale: float = Field(0.5, gt=0, le=1)  # work at this fraction of the input size
    history: int = Field(500, ge=1)  # OpenCV default
    var_threshold: float = Field(16.0, gt=0)  # OpenCV default
    detect_shadows: bool = False  # shadows count as background when False
    learning_rate: float = Field(-1.0, le=1)  # -1: OpenCV's automatic rate


class KNNConfig(_Model):
    """OpenCV's k-nearest-neighbour background subtractor, a baseline."""

    process_scale: float = Field(0.5, gt=0, le=1)  # work at this fraction of the input size
    history: int = Field(500, ge=1)  # OpenCV default
    dist2_threshold: float = Field(400.0, gt=0)  # OpenCV default
    detect_shadows: bool = False  # shadows count as background when False
    learning_rate: float = Field(-1.0, le=1)  # -1: OpenCV's automatic rate
