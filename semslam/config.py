"""Run configuration: nested pydantic models with defaults.

Precedence (lowest to highest): defaults, ``SEMSLAM_*`` environment variables
(nested with ``__``, e.g. ``SEMSLAM_RECORDING__JPEG_QUALITY=60``), the
``--config`` YAML file, then command-line options. The effective config is
written as ``config.yaml`` next to every result.

Both inputs are read as hostile. A ``SEMSLAM_*`` variable that is empty counts as unset; a list
option takes ``a,b`` or JSON ``["a", "b"]``; a group of options takes JSON ``{...}``; a bad value is
a :class:`~semslam.errors.ConfigError` that names the variable. A config file is UTF-8 YAML of at
most :data:`MAX_CONFIG_BYTES`, nested at most :data:`MAX_YAML_DEPTH` levels, whose aliases expand
to at most :data:`MAX_YAML_NODES` nodes (no "billion laughs"), read by the safe loader (no
``!!python`` tags). Numbers are finite (no ``nan`` or ``inf``) throughout.
"""

from __future__ import annotations

import json
import math
import os
import types
import typing
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from semslam.errors import ConfigError

#: the largest config file read (bytes)
MAX_CONFIG_BYTES = 1 << 20
#: the deepest nesting of lists and mappings in a config file
MAX_YAML_DEPTH = 64
#: the most nodes a config file may hold once its aliases are expanded
MAX_YAML_NODES = 100_000
#: focal lengths (pixels) outside this range are refused (``source_options.intrinsics``, ``camera.txt``)
FOCAL_RANGE_PX = (1.0, 1e6)
#: depth scales (raw units per metre) outside this range are refused
DEPTH_SCALE_RANGE = (1e-3, 1e9)
#: the default ``source_options.max_image_pixels``: 40 MP, larger than any RGB-D camera's frame
DEFAULT_MAX_IMAGE_PIXELS = 40_000_000


def intrinsics_problem(fx: float, fy: float, cx: float, cy: float) -> str | None:
    """What is wrong with pinhole intrinsics (pixels), or None."""
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
        return f"intrinsics must be finite numbers, got fx={fx:g} fy={fy:g} cx={cx:g} cy={cy:g}"
    lo, hi = FOCAL_RANGE_PX
    if not (lo <= fx <= hi and lo <= fy <= hi):
        return f"focal lengths must be {lo:g}..{hi:g} pixels, got fx={fx:g} fy={fy:g}"
    return None


def depth_scale_problem(s: float) -> str | None:
    """What is wrong with a depth scale (raw units per metre), or None."""
    lo, hi = DEPTH_SCALE_RANGE
    if not (math.isfinite(s) and lo <= s <= hi):
        return f"depth scale must be {lo:g}..{hi:g} raw units per metre, got {s:g}"
    return None


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class NoOptions(_Model):
    """For components that take no options: any key is an error."""


class ComponentOptions(_Model):
    """Base for component option models: unknown keys are errors."""


class SourceOptions(_Model):
    frames: int | None = Field(None, ge=1)  # read at most this many frames
    start: int = Field(0, ge=0)  # skip this many frames first
    stride: int = Field(1, ge=1)  # keep every n-th frame
    assoc_tolerance_s: float = Field(0.02, gt=0)  # rgb/depth/gt association tolerance (TUM)
    intrinsics: tuple[float, float, float, float] | None = None  # fx fy cx cy override (focal lengths 1..1e6 px)
    depth_scale: float | None = Field(None, gt=0)  # raw depth units per metre override (1e-3..1e9)
    on_bad_frame: str = Field("skip", pattern="^(skip|error)$")  # corrupt frame: skip with a warning, or stop
    prefetch: int = Field(4, ge=0)  # frames decoded ahead on a reader thread (0: read inline)
    allow_outside: bool = False  # TUM: read files that rgb.txt/depth.txt name (or links) outside the dataset folder
    max_image_pixels: int = Field(DEFAULT_MAX_IMAGE_PIXELS, ge=0)  # refuse images whose header says more pixels, before decoding (0: no limit, any format OpenCV reads)

    @field_validator("intrinsics")
    @classmethod
    def _intrinsics(cls, v: tuple[float, float, float, float] | None) -> Any:
        if v is not None and (problem := intrinsics_problem(*v)):
            raise ValueError(problem)
        return v

    @field_validator("depth_scale")
    @classmethod
    def _depth_scale(cls, v: float | None) -> Any:
        if v is not None and (problem := depth_scale_problem(v)):
            raise ValueError(problem)
        return v


class SyntheticOptions(_Model):
    seed: int = 0  # scene, appearance and motion all follow from the seed
    frames: int = Field(120, ge=1)  # sequence length
    width: int = Field(640, ge=32)
    height: int = Field(480, ge=24)
    fps: float = Field(30.0, gt=0)
    people: int = Field(2, ge=0)  # people-like movers
    furniture: int = Field(6, ge=0)  # static furniture pieces
    office_chairs: int = Field(0, ge=0)  # swivel office chairs placed after the furniture (class chair; hard negatives for a person detector)
    loop: bool = False  # camera trajectory returns to its start (loop closure tests)
    background: str | None = None  # a real static TUM-layout folder to composite movers into
    background_stride: int = Field(1, ge=1)  # compositing: every n-th frame of that folder (2: a camera twice as fast, footage at half the rate; the movers keep to the frames' time stamps)
    mover_distance: tuple[float, float] | None = None  # compositing: walk this far (m) ahead of the first view; default from the view
    movers: list[str] | None = None  # mover kinds of semslam.sim.catalogue, one mover each (e.g. [door_swing, person_pause]); None: `people` walkers and sometimes a dog


class FusionOptions(_Model):
    dilate_px: int = Field(5, ge=0)  # grow the fused dynamic mask by this many pixels
    confirm_overlap: float = Field(0.2, ge=0.0, le=1.0)  # a detector's candidate region joins the fused mask when this fraction of it is in another detector's mask
    verdict_frames: int = Field(3, ge=0)  # a segmenter's verdict on its candidates stands for the run's first frames (too few earlier ones to confirm motion; chosen on the tuning set)
    # per-instance fusion (semslam_plugins.fusion), with a segmenter's instances and a motion detector in the run
    instances: bool = True  # judge each segmented instance whole (false: the union with candidate confirmation)
    instance_min_score: float = Field(0.3, ge=0.0, le=1.0)  # instances scoring less are not judged (the motion masks pass over them)
    # an instance of these classes outside the segmenter's own mask is dynamic when confirm_overlap of it moves (default: semslam.MOVING_CLASS_NAMES)
    moving_classes: list[str] = Field(default_factory=lambda: list(__import__("semslam.classes", fromlist=["_"]).MOVING_CLASS_NAMES))
    instance_overlap: float = Field(0.5, ge=0.0, le=1.0)  # ... one of another class when the (trusted) motion masks cover this fraction of it
    instance_veto: bool = True  # drop the motion pixels on an instance judged static ...
    veto_cover: float = Field(0.1, ge=0.0, le=1.0)  # ... unless they cover at least this fraction of it (a part of it moves, or its class is wrong; 1: always dropped)
    # the motion masks are trusted (they confirm instances; kept outside instances) while this share of their pixels lies on or near the segmenter's movers (0: always; the mask guard checks them against the camera motion)
    motion_trust: float = Field(0.0, ge=0.0, le=1.0)
    trust_min_px: int = Field(3000, ge=1)  # a frame's share counts when the motion masks hold this many pixels
    near_px: int = Field(3, ge=0)  # untrusted motion outside instances is kept only this close to a dynamic instance
    depth_gate_m: float = Field(0.5, ge=0.0)  # a dynamic instance's pixels farther than this from its median depth are left out (0: off) ...
    depth_gate_rel: float = Field(0.2, ge=0.0)  # ... or farther than this fraction of the median depth, whichever is larger
    trail_px: int = Field(20, ge=0)  # motion this close (px) outside a dynamic instance and behind it (past its depth gate) is dropped: the background it uncovers (0: off)
    persist_px: int = Field(4, ge=0)  # motion outside every instance is kept only where a region of it touches the previous frame's, grown by this many pixels: noise blinks, a mover stays (0: off)
    clip_px: int = Field(5, ge=0)  # motion joined to a dynamic instance keeps its pieces beyond this many px of it only on tracks of their own off the camera motion (0: off)


class GuardOptions(_Model):
    """The mask guard between the fuser and the odometry (:mod:`semslam.guard`): every mask is
    checked against the camera motion estimated without it (:mod:`semslam.motion`)."""

    enabled: bool = True  # check every frame's mask (false: the fused mask goes to the odometry as it is)
    scale: float = Field(0.5, gt=0, le=1)  # track at this fraction of the input size (the "processing px" below) ...
    segment_scale: float = Field(0.5, gt=0, le=1)  # ... and decide per segment at this fraction of that
    max_tracks: int = Field(300, ge=20)  # LK tracks followed from frame to frame
    inlier_px: float = Field(1.0, gt=0)  # a track is on the frame-to-frame camera motion within this reprojection error (processing px) ...
    inlier_drift_m: float = Field(0.0, ge=0)  # ... plus the shift this error of the motion's translation gives a point at its depth (the tracks' verdict only; 0: off, as measured)
    inlier_abs_m: float = Field(0.03, ge=0)  # ... and within abs + rel * depth in 3D where both frames have depth
    inlier_rel: float = Field(0.03, ge=0)
    iterations: int = Field(100, ge=10)  # RANSAC hypotheses (3-point Kabsch)
    baseline: int = Field(5, ge=1)  # ... and on the motion over up to this many frames (a slow mover's drift adds up faster than the camera's error) ...
    baseline_px: float = Field(1.5, gt=0)  # ... within this reprojection error (processing px) ...
    baseline_drift_m: float = Field(0.0, ge=0)  # ... plus the shift this much drift of the chained motion per frame gives a point at its depth (0: off, as measured)
    aperture: bool = False  # both tests call a track off the camera motion only by its error along what its LK window pins down (along a stripe or blurred edge, the aperture problem, in the ratio of the window's gradients); off along a stripe alone it is unknown; the motion is the same either way (off, as measured: fewer false alarms on static clutter, slow and camouflaged movers lost)
    noise_ref_px: float = Field(
        0.0, ge=0
    )  # both tests' tolerances grow with the fit's measured noise (the median reprojection error of its inliers, median over noise_frames) beyond this (processing px; 0.13: 7-Scenes 000-099's level at 0.3° a frame, where they were chosen), and so does lk_vibe_rgbd's window for surfaces that left (left_window_noise): a track off the motion by the plain ones only is unknown; the motion is the same either way (0: off, as measured: far fewer false alarms at a faster camera on the tuning set, the evaluation kinds' mask F1 level, slow movers there lost)
    noise_frames: int = Field(5, ge=1)  # ... over this many frames
    min_inliers: int = Field(12, ge=4)  # fewer supporting tracks: the motion is unknown, the mask goes unchecked by tracks
    step_abs_m: float = Field(0.03, ge=0)  # segments break at depth steps above abs + rel * depth
    step_rel: float = Field(0.03, ge=0)
    structure_fraction: float = Field(0.3, gt=0, le=1)  # segments larger than this share of the image are structure: never filled
    fill: float = Field(0.3, ge=0, le=1)  # a segment the mask covers this much of is dynamic as a whole (unless its tracks say static)
    evidence_px: float = Field(12.0, ge=1)  # a moving track is evidence this far around it (processing px) ...
    fill_support: float = Field(0.5, ge=0, le=1)  # ... and a segment is filled whole when the proposal and that evidence cover this share of it
    edge_px: float = Field(3.0, ge=0)  # tracks off the camera motion this close to a depth discontinuity are not motion evidence (an occluding edge drags them; processing px)
    min_moving_tracks: int = Field(2, ge=1)  # tracks off the camera motion that make a touched segment dynamic ...
    moving_share: float = Field(0.5, ge=0, le=1)  # ... when they are at least this share of its tracks
    strong_tracks: int = Field(6, ge=1)  # a segment of any size, touched by the proposal or not, with this many tracks off the camera motion ...
    strong_share: float = Field(0.7, ge=0, le=1)  # ... being this share of its tracks is dynamic whole
    static_tracks: int = Field(4, ge=1)  # a segment with this many tracks ...
    static_share: float = Field(0.85, ge=0, le=1)  # ... this share on the camera motion is static: its mask is released
    release_quiet: int = Field(10, ge=0)  # ... and none of them left the camera motion in the last this many frames (a mover that slows or stops passes for static soon after; 0: off)
    confirm_frames: int = Field(2, ge=1)  # a track counts as static evidence once on the camera motion this many frames in a row
    memory: bool = True  # carry the final mask into the next frame
    continue_fill: bool = True  # a segment dynamic in the last frame (its carried mask covers the fill share) stays dynamic whole ...
    continue_cover: float = Field(0.2, ge=0, le=1)  # ... while the proposal covers more than this share of it and none of its tracks is confirmed static (chosen on the tuning set)
    release_frames: int = Field(30, ge=1)  # a carried segment is released after this many frames without motion evidence
    hold_min_frames: int = Field(3, ge=1)  # only what showed motion evidence in this many frames is carried ...
    memory_overlap: float = Field(0.1, ge=0, le=1)  # ... and a carried piece this much under the current evidence is not (the mover is still seen)
    memory_out: bool = True  # the memory's carried pixels beside static evidence join the mask (false: they are only carried on); this and memory_depth: runs without a segmenter only
    memory_pieces: bool = True  # without a segmenter: carried pieces whose own tracks moved lately (and do not say background) stay on a segment that static evidence beside them keeps from being held whole (a mover stopped on the floor or beside a door frame) ...
    memory_pieces_seen: int = Field(5, ge=1)  # ... once they showed motion evidence in this many frames
    memory_depth: float = Field(0.05, ge=0)  # ... except where the depth seen now is at most this fraction beyond the carried depth (the mover is still there; farther: it left; 0: all goes)
    uncovered_gap_m: float = Field(
        0.08, ge=0
    )  # a masked pixel where the last frame's mask, carried here, lay on a surface nearer than the one seen now by more than this (+ uncovered_gap_rel x depth) is background a mover uncovered: not masked (0: off; needs memory; off with a segmenter in the run, whose fuser has fusion.trail_px) ...
    uncovered_gap_rel: float = Field(0.05, ge=0)
    beside_px: int = Field(0, ge=0)  # static tracks count as beside the carried mask (and end its hold) only this far outside it (guard px; its rim may fall just outside)
    lookahead: int | None = Field(
        None, ge=0, le=30
    )  # re-decide the first frames once this many later ones are checked (segments whose tracks then move, or that later masks carried back cover, are added); their odometry waits as long. 0: off. None: the odometry backend's own guard_lookahead (open3d and keyframe_graph 3, chosen on the tuning set, where they gain; kiss_icp and orbslam3 0: KISS-ICP loses)
    lookahead_frames: int = Field(12, ge=1)  # ... the frames from the run's start that wait for it (chosen on the tuning set); later frames go through at once
    lookahead_carry: bool = True  # ... and the later frames' masks, carried back with the camera motion, add where this frame's depth agrees (the mover was already there)
    dense_release: bool = (
        False  # release a masked piece that only a segmenter claims when its depth, moved with the camera motion into earlier frames, meets what they saw (no track needed: plain surfaces)
    )
    dense_semantic: float = Field(0.75, ge=0, le=1)  # ... at least this share of the piece claimed by segmenters alone
    dense_frames: tuple[int, int] = (3, 6)  # ... checked against the frames this many back, both
    dense_known: float = Field(0.5, ge=0, le=1)  # ... when both saw at least this share of the piece ...
    dense_moved_px: float = Field(
        0.1, ge=0
    )  # ... and saw through it (what stood there left) on at most this many pixels per pixel of its outline (static pieces of 7-Scenes 000-099: 0.022 at the 99th percentile; the tuning kinds' movers mostly above 0.2)
    min_piece_px: int = Field(
        300, ge=0
    )  # a piece of the mask smaller than this (px of a 640 x 480 frame, scaled with the input's area) without a track off the camera motion in it or a pixel only a segmenter claims is dropped: a speck of noise (0: off)
    min_piece_px_segmented: int = Field(1500, ge=0)  # ... instead, with a segmenter in the run (its instances vouch for the movers it knows; chosen on the tuning set; 0: off)
    pose_check: bool = True  # on a backend that can try a mask without committing to it (trial_pose: kiss_icp), the masked pose is checked against the unmasked one: the one farther from the mask-blind motion is not used
    pose_check_lever_m: float = Field(2.0, ge=0)  # ... the gap of a pose to that motion: the shift it gives a point this far ahead (translation + lever x rotation angle)
    pose_check_margin_m: float = Field(0.01, ge=0)  # ... the unmasked pose is taken when its step gap is smaller by more than this (and its place gap smaller too)
    static_floor: float = Field(0.2, ge=0, le=1)  # keep at least this share of the valid depth static
    max_support_loss: float = Field(0.5, ge=0, le=1)  # the mask may take at most this share of the camera motion's tracks


class RefineOptions(_Model):
    """The edge snap (:mod:`semslam.refine`): the checked mask's outline moved onto the frame's
    depth edges, within ``band_px`` of where the detectors and the guard drew it."""

    band_px: int = Field(4, ge=0, le=16)  # look this far on either side of the outline (0: off)
    window_px: int = Field(7, ge=1, le=32)  # average the interior's and the exterior's depth this far around a pixel (beyond the band)
    min_gap_m: float = Field(0.05, ge=0)  # decide only where interior and exterior depth differ by more than this ...
    min_gap_rel: float = Field(0.03, ge=0)  # ... and this share of the depth


#: where ``recording.live: connect`` streams by default: a viewer (or ``rerun --serve-grpc``) on this machine
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"


class RecordingOptions(_Model):
    """What the run records (``recording.rrd``) and, with ``live``, streams to a viewer as it goes.

    A live viewer gets the file's rows, through the same recording stream and after the same
    blueprint; it sees the batched rows (images, masks, poses, scalars) up to ``batch_frames``
    frames late (``batch_frames: 1`` for the smoothest live view).
    """

    enabled: bool = True  # write recording.rrd
    jpeg_quality: int = Field(80, ge=10, le=100)  # RGB compression
    source_jpeg: bool = True  # log a source's own JPEG colour bytes (compressed bag topics) as they are instead of encoding the decoded image again
    log_depth: bool = True
    depth_every: int = Field(3, ge=1)  # log depth every n frames
    depth_scale: float = Field(0.5, gt=0, le=1)  # log depth resampled by this factor (its own pinhole: world/camera/depth)
    log_masks: bool = True
    map_every: int = Field(30, ge=1)  # log the growing map (and trajectories) every n frames
    map_max_points: int = Field(40_000, ge=1000)  # cap on logged map points (a random subset)
    intermediates_every: int = Field(3, ge=1)  # log detectors' own intermediates (detectors/...) every n frames
    batch_frames: int = Field(30, ge=1)  # send images, masks, transforms and scalars in column batches of n frames (about a second; 1: every frame, the smoothest live view)
    file: bool = True  # write recording.rrd (false: only stream to the live viewer)
    live: Literal["spawn", "connect", "serve"] | None = (
        None  # also stream the run as it goes: spawn the native viewer, connect to a running viewer or gRPC server (connect_url), or serve the web viewer from the run process
    )
    connect_url: str = DEFAULT_CONNECT_URL  # live: connect; a port alone stands for rerun+http://127.0.0.1:PORT/proxy
    grpc_port: int = Field(9876, ge=0, le=65535)  # live: spawn, the viewer's port; serve, the gRPC server's port (0: a free port)
    web_port: int = Field(9090, ge=0, le=65535)  # live: serve, the web viewer's port (0: a free port)
    serve_bind: str = "127.0.0.1"  # live: serve, the address the gRPC server listens on (0.0.0.0: every interface)
    server_memory_limit: str = "1GiB"  # live: serve, what the gRPC server keeps for viewers that connect late (beyond it the oldest rows go; the file keeps them)
    serve_linger_s: float = Field(2.0, ge=0)  # live: serve, keep serving this long after the run so that open viewers get its last rows

    @field_validator("live", mode="before")
    @classmethod
    def _no_live(cls, v: Any) -> Any:
        return None if isinstance(v, str) and v.strip().lower() in ("", "none", "off", "false", "no") else v

    @field_validator("connect_url", mode="before")
    @classmethod
    def _connect_url(cls, v: Any) -> Any:
        if isinstance(v, int) or (isinstance(v, str) and v.strip().isdigit()):
            return f"rerun+http://127.0.0.1:{int(v)}/proxy"
        if isinstance(v, str):
            v = v.strip()
            scheme, _, rest = v.partition("://")
            if scheme not in ("rerun", "rerun+http", "rerun+https") or not rest.split("/", 1)[0] or not v.endswith("/proxy"):
                raise ValueError("expected rerun+http://HOST:PORT/proxy (or rerun://, rerun+https://), or a port")
        return v

    @model_validator(mode="after")
    def _something_to_record(self) -> RecordingOptions:
        if self.live and not self.enabled:
            raise ValueError("recording.live needs recording.enabled (to stream without writing recording.rrd, set recording.file: false)")
        if self.enabled and not self.file and not self.live:
            raise ValueError("recording.file: false records nothing without recording.live (to record nothing, set recording.enabled: false)")
        return self


class RunConfig(BaseSettings):
    """Everything one ``semslam run`` needs."""

    model_config = SettingsConfigDict(env_prefix="SEMSLAM_", env_nested_delimiter="__", extra="forbid", allow_inf_nan=False)

    source: str = "synthetic"  # a TUM folder, a bag, or "synthetic"
    detectors: list[str] = Field(default_factory=lambda: ["lk_vibe_rgbd"])  # dynamic detectors / segmenters (the mask guard checks their fused mask: guard)
    odometry: str = "open3d"  # one odometry backend
    writers: list[str] = Field(default_factory=lambda: ["map_ply", "semantic_map", "tsdf_mesh", "objects"])  # map writers
    plugins: list[str] = Field(default_factory=list)  # extra plugin modules (dotted path or .py file)
    out: Path | None = None  # results folder; default: a new folder under recordings/
    save_masks: bool = False  # write masks/<timestamp>.png of the fused mask
    source_options: SourceOptions = Field(default_factory=SourceOptions)
    synthetic: SyntheticOptions = Field(default_factory=SyntheticOptions)
    fusion: FusionOptions = Field(default_factory=FusionOptions)
    guard: GuardOptions = Field(default_factory=GuardOptions)
    refine: RefineOptions = Field(default_factory=RefineOptions)
    recording: RecordingOptions = Field(default_factory=RecordingOptions)
    components: dict[str, dict[str, Any]] = Field(default_factory=dict)  # per-component options by name
    blas_threads: int = Field(1, ge=0)  # BLAS threads (numpy's and OpenCV's OpenBLAS) during a run; 0: the libraries' own default
    deterministic: bool = False  # the same frames and options give the same numbers: Open3D on one thread during the run (its multi-threaded reductions differ in the last bits from run to run, and the odometry amplifies them); ORB-SLAM3 runs threads of its own and still varies

    @field_validator("detectors", "writers", "plugins", mode="before")
    @classmethod
    def _split(cls, v: Any) -> Any:
        if isinstance(v, str):
            return _split_list(v)
        return v

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings, file_secret_settings):
        return init_settings, EnvSource(settings_cls)

    def component_options(self, name: str) -> dict[str, Any]:
        return dict(self.components.get(name, {}))

    def to_yaml(self) -> str:
        data = self.model_dump(mode="json")
        return yaml.safe_dump(data, sort_keys=False)


def _split_list(v: str) -> list[Any]:
    """A list as users write it: JSON (``["a", "b"]``) or comma separated (``a,b``)."""
    v = v.strip()
    if v.startswith("["):
        return _json_of(v, list, "not a JSON list")
    return [p.strip() for p in v.split(",") if p.strip()]


def _json_of(v: str, kind: type, what: str) -> Any:
    """``v`` parsed as JSON, which must be a ``kind``; else a ValueError saying ``what``."""
    try:
        out = json.loads(v)
    except ValueError as e:
        raise ValueError(f"{what} ({e})") from None
    if not isinstance(out, kind):
        raise ValueError(what)
    return out


# -- SEMSLAM_* environment variables ------------------------------------------------------------

ENV_PREFIX = "SEMSLAM_"


def _unwrap(ann: Any) -> tuple[Any, bool]:
    """``(the annotation without None, whether None is allowed)``."""
    args = typing.get_args(ann)
    if typing.get_origin(ann) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return (rest[0] if len(rest) == 1 else typing.Union[tuple(rest)]), True
    return ann, False


def _field_annotation(model: Any, key: str) -> Any:
    """The annotation of ``key`` in ``model`` (a pydantic model class, ``dict[str, X]`` or Any); Any when unknown."""
    if isinstance(model, type) and issubclass(model, BaseModel):
        f = model.model_fields.get(key)
        return f.annotation if f is not None else Any
    if typing.get_origin(model) is dict:
        args = typing.get_args(model)
        return args[1] if len(args) == 2 else Any
    return Any


def _env_value(name: str, raw: str, ann: Any) -> Any:
    """The value of one variable for a field annotated ``ann``."""
    ann, optional = _unwrap(ann)
    origin = typing.get_origin(ann) or ann
    if optional and raw.strip().lower() in ("none", "null"):
        return None
    try:
        if origin in (list, tuple, set):
            return _split_list(raw)
        if origin is dict or (isinstance(origin, type) and issubclass(origin, BaseModel)):
            return _json_of(raw, dict, "expected a JSON object {...}")
    except ValueError as e:
        raise ConfigError(f"{name}: {e} (got {_short(raw)})") from None
    return raw


def read_env(environ: typing.Mapping[str, str] | None = None) -> tuple[dict[str, Any], dict[tuple[str, ...], str]]:
    """The options that ``SEMSLAM_*`` variables set, and the variable behind each option path.

    Names are case-insensitive and nest with ``__``; a variable whose first part is not an
    option (``SEMSLAM_SHARED_DATA``) is not the configuration's and is left alone; an empty one
    counts as unset.

    :raises ConfigError: a value that is not UTF-8 text, or not the JSON or list its option takes
    """
    environ = os.environ if environ is None else environ
    data: dict[str, Any] = {}
    origin: dict[tuple[str, ...], str] = {}
    for name in sorted(environ):
        if not name.upper().startswith(ENV_PREFIX):
            continue
        raw = environ[name]
        keys = tuple(name[len(ENV_PREFIX) :].lower().split("__"))
        if keys[0] not in RunConfig.model_fields or raw == "":
            continue
        try:
            raw.encode("utf-8")
        except UnicodeEncodeError as e:
            bad = raw[e.start].encode("utf-8", "surrogateescape") if 0xDC80 <= ord(raw[e.start]) <= 0xDCFF else b"?"
            raise ConfigError(f"{name}: not UTF-8 text (byte 0x{bad[0]:02x} at column {e.start + 1})") from None
        if any(not k for k in keys):
            raise ConfigError(f"{name}: empty part in the name; nest options with a double underscore (SEMSLAM_RECORDING__JPEG_QUALITY)")
        ann: Any = RunConfig
        for k in keys:
            ann = _field_annotation(_unwrap(ann)[0], k)
        value = _env_value(name, raw, ann)
        node = data
        for depth, k in enumerate(keys[:-1]):
            nxt = node.setdefault(k, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"{name}: {'.'.join(keys[: depth + 1])} is set by another variable to a value, not a group of options")
            node = nxt
        if isinstance(value, dict) and isinstance(node.get(keys[-1]), dict):
            value = _deep_update(value, node[keys[-1]])  # the nested variables win over a JSON group
        node[keys[-1]] = value
        origin[keys] = name
    return data, origin


class EnvSource(PydanticBaseSettingsSource):
    """``SEMSLAM_*`` variables as :func:`read_env` reads them."""

    def __init__(self, settings_cls: type[BaseSettings]) -> None:
        super().__init__(settings_cls)
        self.data, self.origin = read_env()

    def get_field_value(self, field, field_name: str) -> tuple[Any, str, bool]:  # pragma: no cover - __call__ does it all
        return self.data.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return self.data


def _short(v: Any, n: int = 80) -> str:
    """``repr(v)``, cut to about ``n`` characters."""
    r = repr(v)
    return r if len(r) <= n else r[: n - 4] + " ..."


def _deep_update(base: dict[str, Any], upd: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in upd.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_update(out[k], v)
        else:
            out[k] = v
    return out


_YamlLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _check_yaml_shape(text: str, p: Path) -> None:
    """Refuse YAML nested deeper than :data:`MAX_YAML_DEPTH`, with recursive aliases, or whose
    aliases expand beyond :data:`MAX_YAML_NODES` nodes: one pass over the parser's events,
    before anything is built."""
    loader = _YamlLoader(text)
    stack: list[list[Any]] = []  # [expanded nodes so far, anchor] of each open list or mapping
    anchors: dict[str, int] = {}  # the expanded size of each anchored node
    total = 0

    def add(n: int, mark) -> None:
        nonlocal total
        if stack:
            stack[-1][0] += n
        total += n
        if total > MAX_YAML_NODES or (stack and stack[-1][0] > MAX_YAML_NODES):
            raise ConfigError(f"{p}:{mark.line + 1}: aliases expand the document beyond {MAX_YAML_NODES} nodes; refusing it (a YAML bomb?)")

    try:
        while loader.check_event():
            ev = loader.get_event()
            if isinstance(ev, (yaml.SequenceStartEvent, yaml.MappingStartEvent)):
                stack.append([1, ev.anchor])
                if len(stack) > MAX_YAML_DEPTH:
                    raise ConfigError(f"{p}:{ev.start_mark.line + 1}: nested deeper than {MAX_YAML_DEPTH} levels")
            elif isinstance(ev, (yaml.SequenceEndEvent, yaml.MappingEndEvent)):
                n, anchor = stack.pop()
                if anchor is not None:
                    anchors[anchor] = n
                if stack:
                    stack[-1][0] += n
            elif isinstance(ev, yaml.ScalarEvent):
                if ev.anchor is not None:
                    anchors[ev.anchor] = 1
                add(1, ev.start_mark)
            elif isinstance(ev, yaml.AliasEvent):
                if any(a == ev.anchor for _, a in stack):
                    raise ConfigError(f"{p}:{ev.start_mark.line + 1}: alias *{ev.anchor} refers to a node that holds it (a recursive alias)")
                add(anchors.get(ev.anchor, 1), ev.start_mark)
    finally:
        loader.dispose()


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Read a YAML config file (safe loader, the limits of this module) into a plain dict.

    :raises ConfigError: unreadable, too large, not UTF-8, not YAML, too deep, a YAML bomb, a
      ``!!python`` tag, or not a mapping of names (the message names the file, and the line
      where there is one)
    """
    p = Path(path)
    try:
        with open(p, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as e:
        raise ConfigError(f"{p}: cannot read config file ({e.strerror or e})") from e
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{p}: config file is larger than {MAX_CONFIG_BYTES // 1024} KiB; refusing it")
    from semslam.io import utf8_text

    try:
        text = utf8_text(raw, p)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    try:
        _check_yaml_shape(text, p)
        data = yaml.load(text, Loader=_YamlLoader)  # noqa: S506 - the safe loader
    except yaml.YAMLError as e:
        raise ConfigError(f"{p}: not valid YAML ({e})") from e
    except (ValueError, TypeError, OverflowError) as e:  # a tagged scalar the safe constructor cannot convert
        raise ConfigError(f"{p}: not valid YAML ({type(e).__name__}: {e})") from e
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping of config keys at top level, got {type(data).__name__}")
    bad = [k for k in data if not isinstance(k, str)]
    if bad:  # YAML allows any key ("? " alone is a null key); config keys are names
        raise ConfigError(f"{p}: config keys must be names, got {bad[0]!r}")
    return data


def build_config(file: str | Path | None = None, **overrides: Any) -> RunConfig:
    """Build the effective config from defaults, env, an optional YAML file and overrides.

    Overrides whose value is ``None`` are ignored; nested overrides may be given
    as dicts (``synthetic={"seed": 3}``).
    """
    file_data: dict[str, Any] = read_config_file(file) if file else {}
    clean = {k: v for k, v in overrides.items() if v is not None}
    data = _deep_update(file_data, clean)
    try:
        return RunConfig(**data)
    except ValidationError as e:
        raise config_error(e, data, file) from e


def _has(data: Any, loc: tuple[Any, ...]) -> bool:
    """Whether ``data`` sets the value at ``loc`` (or a value above it that is not a mapping)."""
    for k in loc:
        if not isinstance(data, dict):
            return True
        if k not in data:
            return False
        data = data[k]
    return True


def config_error(e: ValidationError, data: dict[str, Any], file: str | Path | None = None) -> ConfigError:
    """A :class:`ConfigError` for a failed validation of ``data`` (from ``file``, if any, and
    overrides) over the ``SEMSLAM_*`` environment: each problem named by where it came from."""
    try:
        _, origin = read_env()
    except ConfigError:
        origin = {}
    lines, env_only = [], True
    for err in e.errors():
        loc = tuple(str(x) for x in err["loc"])
        dotted = ".".join(loc)
        var = next((origin[loc[:k]] for k in range(len(loc), 0, -1) if loc[:k] in origin), None)
        if var is None and len(loc) <= 1:  # a whole group's own check: any variable under it
            var = next((v for key, v in origin.items() if key[: len(loc)] == loc), None)
        if var is not None and not _has(data, loc):
            lines.append(f"{var}: {_msg(err)} (got {_short(err.get('input'))})")
        else:
            env_only = False
            lines.append(f"{dotted}: {_msg(err)} (got {_short(err.get('input'))})")
    if env_only and len(lines) == 1:
        return ConfigError(lines[0])
    where = f"{file}: " if file and not env_only else ""
    return ConfigError(f"{where}invalid configuration:\n  " + "\n  ".join(lines))


def validate_options(model: type[BaseModel], options: dict[str, Any], component: str) -> Any:
    """Validate a component's options dict against its pydantic model, naming the component."""
    try:
        return model(**(options or {}))
    except ValidationError as e:
        lines = [f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']}" for err in e.errors()]
        raise ConfigError(f"component {component!r}: invalid options:\n  " + "\n  ".join(lines)) from e


def _msg(err: dict[str, Any]) -> str:
    """A pydantic error's message without its ``Value error, `` prefix."""
    return str(err["msg"]).removeprefix("Value error, ")
