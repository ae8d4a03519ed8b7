"""The hook specifications: the whole plugin API of semslam.

Two kinds of hooks exist.

*Registration hooks* (``semslam_register_*``) are called once when the plugin
manager is built. They return component **classes**; semslam instantiates only
the components a run selects by name (``--detector lk_vibe,yolact``,
``--odometry open3d``, ``--writers map_ply``). A component class has a class
attribute ``name`` (what users type), and is constructed as ``cls(config)``
where ``config`` is the component's options dict from the run config (validated
by the component itself, usually through a pydantic model on ``cls.Config``).

*Per-frame hooks* are implemented as methods on component instances: while a
run is active, semslam registers the selected instances with the plugin
manager, so their methods take part in these hooks. A module-level
implementation of a per-frame hook (for example an observer that only
implements :func:`semslam_frame_done`) takes part in every run.

Set ``SEMSLAM_TRACE_HOOKS=1`` to log every hook call.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import pluggy

if TYPE_CHECKING:
    import numpy as np
    import typer

    from semslam.context import FrameContext, RunContext
    from semslam.types import DynamicMask, Frame, FrameResult, Instance, PoseEstimate

hookspec = pluggy.HookspecMarker("semslam")
hookimpl = pluggy.HookimplMarker("semslam")


# -- registration ---------------------------------------------------------------------------


@hookspec
def semslam_register_sources() -> list[type]:
    """Return source classes (frame readers).

    A source class has ``name``, a classmethod ``can_open(spec: str) -> bool``
    telling whether it reads the given SOURCE argument, and is constructed as
    ``cls(spec, config)``; instances are iterables of :class:`~semslam.types.Frame`
    with ``len()``, ``intrinsics`` and ``description``.
    """


@hookspec
def semslam_register_detectors() -> list[type]:
    """Return dynamic-pixel detector / segmenter classes.

    Their instances implement :func:`semslam_detect_dynamic` and/or
    :func:`semslam_segment`.
    """


@hookspec
def semslam_register_odometry() -> list[type]:
    """Return odometry backend classes; instances implement :func:`semslam_estimate_pose`."""


@hookspec
def semslam_register_map_writers() -> list[type]:
    """Return map writer classes; instances implement :func:`semslam_update_map` and
    :func:`semslam_write_outputs`."""


# -- run lifecycle --------------------------------------------------------------------------


@hookspec
def semslam_register_commands(cli: typer.Typer) -> None:
    """Add commands to the ``semslam`` command line.

    Called once when the command line starts, with its :class:`typer.Typer` application;
    add a command group with ``cli.add_typer(my_app, name="mine")`` or a single command with
    ``cli.command("mine")(function)``. The built-in ``yolact`` and ``vocab`` commands arrive
    this way. Import heavy modules inside the commands, not here: every ``semslam`` call pays
    for this hook.
    """


@hookspec
def semslam_run_start(run: RunContext) -> None:
    """Called once before the first frame, after every selected component is registered.

    :param run: the run's context (config, source, output folder, shared state).
    """


@hookspec
def semslam_run_end(run: RunContext) -> None:
    """Called once after the last frame (also after an interrupted run), before outputs are written."""


# -- per frame ------------------------------------------------------------------------------


@hookspec
def semslam_frame_read(frame: Frame) -> None:
    """Called as each frame is read, on the reader thread, before the stages get it: work that
    depends on the frame alone (the recorder JPEG-encodes the colour image here, while the
    image is still in the cache) overlaps the processing of earlier frames.

    It runs beside the other hooks, on another thread: touch only ``frame`` (leave results in
    ``frame.extras``) and the implementation's own thread-safe state. An exception is logged
    with the frame's index; the frame goes on to the stages.
    """


@hookspec
def semslam_segment(frame: Frame, ctx: FrameContext) -> list[Instance] | None:
    """Segment object instances in ``frame``.

    Every implementation's instances are collected (concatenated) into
    ``ctx.instances`` before :func:`semslam_detect_dynamic` runs, so detectors
    may use them (e.g. a DS-SLAM check that rejects a moving person whole).

    :return: a list of :class:`~semslam.types.Instance`, or ``None`` for no opinion.
    """


@hookspec
def semslam_detect_dynamic(frame: Frame, ctx: FrameContext) -> DynamicMask | None:
    """Mark the pixels of ``frame`` that belong to moving things.

    Every implementation's mask is collected, in ``ctx.masks`` and in the
    recording (``world/camera/image/dynamic/<detector>``).

    :return: a :class:`~semslam.types.DynamicMask` (``True`` = dynamic) or ``None``.
    """


@hookspec(firstresult=True)
def semslam_fuse_masks(frame: Frame, masks: list[DynamicMask], ctx: FrameContext) -> np.ndarray | None:
    """Fuse every detector's mask into one dynamic mask. Stops at the first non-None result.

    The built-in fuser (``trylast``) takes the union; implement this hook with
    ``tryfirst=True`` to replace it. The mask guard then checks the result, and the
    pipeline grows the checked mask by ``config.fusion.dilate_px`` pixels before odometry
    and mapping (metrics, recording and saved masks use the checked mask after the edge
    snap, :mod:`semslam.refine`, not grown).

    :return: ``H x W`` bool, ``True`` = dynamic.
    """


@hookspec(firstresult=True)
def semslam_estimate_pose(frame: Frame, static_mask: np.ndarray, ctx: FrameContext) -> PoseEstimate | None:
    """Estimate the camera pose of ``frame`` from its static pixels. Stops at the first non-None result.

    Exactly one odometry backend is registered during a run. A backend that can try a mask
    without committing to it implements ``trial_pose(frame, static_mask, ctx)`` (the world pose
    it would return, its state unchanged; None when it has none); the pipeline's pose check
    (``guard.pose_check``) then compares the checked mask's pose with the unmasked one and, where
    the mask steered the camera, sets ``ctx.pose_mask`` to the mask whose trial pose the backend
    must return (``static_mask`` stays the checked mask, for what the backend maps).

    :param static_mask: ``H x W`` bool, ``True`` where the pixel may be used.
    :return: a :class:`~semslam.types.PoseEstimate` (camera-to-world).
    """


@hookspec
def semslam_update_map(frame: Frame, pose: PoseEstimate, static_mask: np.ndarray, ctx: FrameContext) -> None:
    """Fuse the static part of ``frame`` into the map(s), at the estimated pose."""


@hookspec
def semslam_frame_done(result: FrameResult, ctx: FrameContext) -> None:
    """Observe a finished frame (metrics, recording, progress). Return values are ignored."""


@hookspec
def semslam_final_trajectory(run: RunContext) -> list[PoseEstimate] | None:
    """Optionally replace the per-frame trajectory at the end of a run (e.g. after a
    pose-graph optimisation or bundle adjustment). The last non-None result wins."""


@hookspec
def semslam_write_outputs(run: RunContext, out_dir: Path) -> list[Path] | None:
    """Write result files into ``out_dir`` (map files, object databases...).

    Paths must stay inside ``out_dir``; write through :func:`semslam.io.atomic_path`.

    :return: the files written.
    """


@hookspec
def semslam_metrics(run: RunContext) -> dict[str, Any] | None:
    """Contribute entries to ``metrics.json`` at the end of a run."""
