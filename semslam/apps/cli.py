"""The ``semslam`` command line."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.markup import escape
from rich.table import Table

from semslam.apps.cli_common import INTERRUPTED, console, fail, out_console, setup_logging, user_errors
from semslam.errors import SemslamError

app = typer.Typer(help="semslam: visual SLAM in dynamic scenes, with clean semantic maps, logged to Rerun.", no_args_is_help=True, add_completion=False)


#: the URL schemes of a viewer's gRPC endpoint (what ``--connect`` takes)
_VIEWER_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


def _live_options(source: str, extra: list[str], spawn: bool, connect: bool, serve: bool) -> tuple[str, str | None, str | None]:
    """SOURCE, the live mode and the ``--connect`` URL from the run's arguments: a viewer URL
    (``rerun+http://HOST:PORT/proxy``) among them is what ``--connect`` streams to."""
    args = [a for a in (source, *extra) if a is not None]
    urls = [a for a in args if a.startswith(_VIEWER_SCHEMES)]
    rest = [a for a in args if a not in urls]
    modes = [m for m, on in (("spawn", spawn), ("connect", connect), ("serve", serve)) if on]
    if len(modes) > 1:
        raise SemslamError(f"{', '.join('--' + m for m in modes)}: pick one; --spawn, --connect and --serve are mutually exclusive")
    if urls and not connect:
        raise SemslamError(f"{urls[0]}: a viewer URL; stream to it with --connect {urls[0]}")
    if len(urls) > 1:
        raise SemslamError(f"--connect takes one URL, got {', '.join(urls)}")
    if len(rest) > 1:
        raise SemslamError(f"one SOURCE, got {', '.join(rest)}")
    return (rest[0] if rest else "synthetic"), (modes[0] if modes else None), (urls[0] if urls else None)


@app.command(context_settings={"allow_extra_args": True})
def run(
    ctx: typer.Context,
    source: str = typer.Argument("synthetic", help="A TUM RGB-D folder, a ROS bag, or 'synthetic' (the built-in sequence)."),
    detector: Optional[str] = typer.Option(None, "--detector", "-d", help="Detector(s), comma separated, e.g. lk_vibe_rgbd,yolact (default: lk_vibe_rgbd)."),
    odometry: Optional[str] = typer.Option(None, "--odometry", "-o", help="Odometry backend (default: open3d)."),
    writers: Optional[str] = typer.Option(None, "--writers", help="Map writers, comma separated (default: map_ply,semantic_map,tsdf_mesh,objects)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Results folder (default: a new folder under recordings/)."),
    frames: Optional[int] = typer.Option(None, "--frames", "-n", help="Process at most N frames."),
    save_masks: bool = typer.Option(False, "--save-masks", help="Write masks/<timestamp>.png (255 = dynamic)."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML config file (see `semslam config`)."),
    plugin: List[str] = typer.Option([], "--plugin", "-p", help="Extra plugin module (dotted name or .py file); repeatable."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Synthetic source: scene seed."),
    no_record: bool = typer.Option(False, "--no-record", help="Do not write recording.rrd (with --spawn, --connect or --serve: only stream it)."),
    spawn: bool = typer.Option(False, "--spawn", help="Stream the run live to a new native Rerun viewer (needs a display)."),
    connect: bool = typer.Option(
        False,
        "--connect",
        help="Stream the run live to a running viewer or `rerun --serve-grpc`: at the URL given after it (rerun+http://HOST:PORT/proxy), by default rerun+http://127.0.0.1:9876/proxy.",
    ),
    serve: bool = typer.Option(False, "--serve", help="Host the web viewer and a gRPC server from the run process and print the viewer's URL; serving ends with the run."),
    resume: bool = typer.Option(False, "--resume", help="Continue an interrupted run in --out (uses its config.yaml)."),
    deterministic: bool = typer.Option(False, "--deterministic", help="The same frames and options give the same numbers (Open3D on one thread; ORB-SLAM3 still varies)."),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Run the pipeline on SOURCE and write the results folder (recording.rrd, trajectory.tum, metrics.json, ...).

    Exit status: 0 when frames were processed; 2 for a user or input error (a bad option or
    source, no frame readable, a plugin that failed or returned a bad value, --out refused, in
    use by another run or on a full disk: `error: ...`); 130 after Ctrl-C (the frames done are
    written); 1 for a bug (one line; --verbose prints the traceback).

    With --spawn, --connect [URL] or --serve the run also streams live to a viewer (recording.rrd is
    written as well unless --no-record); a live viewer sees images, masks and poses up to
    recording.batch_frames frames late (SEMSLAM_RECORDING__BATCH_FRAMES=1 for the smoothest view).
    """
    setup_logging(verbose)
    from semslam.config import build_config

    with user_errors():
        source, live, connect_url = _live_options(source, list(ctx.args), spawn, connect, serve)
    recording: dict = {}
    if live:
        recording = {"live": live, **({"connect_url": connect_url} if connect_url else {}), **({"file": False} if no_record else {})}
    elif no_record:
        recording = {"enabled": False}
    overrides: dict = {"source": source, "detectors": detector, "odometry": odometry, "writers": writers, "out": out, "save_masks": save_masks or None}
    if frames is not None:
        overrides["source_options"] = {"frames": frames}
    if seed is not None:
        overrides["synthetic"] = {"seed": seed}
    if deterministic:
        overrides["deterministic"] = True
    if plugin:
        overrides["plugins"] = list(plugin)
    if recording:
        overrides["recording"] = recording
    with user_errors(verbose=verbose):
        if resume:
            if out is None:
                raise SemslamError("--resume needs --out pointing at the results folder of the interrupted run")
            from semslam.runner import resume_config

            cfg = resume_config(out, recording={"live": live, "file": not (live and no_record), **({"connect_url": connect_url} if connect_url else {})})
        else:
            cfg = build_config(config, **overrides)
        summary = _run_with_progress(cfg, resume)
    _print_summary(summary)
    if summary.interrupted:
        raise typer.Exit(INTERRUPTED)
    if not summary.metrics.get("frames"):
        skipped = summary.metrics.get("frames_skipped", 0)
        why = f"all {skipped} frames were unreadable (see the warnings above)" if skipped else "the source has no frames"
        fail(SemslamError(f"{cfg.source}: no frame processed: {why}"))


def _run_with_progress(cfg, resume: bool = False):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from semslam import runner

    with Progress(TextColumn("[bold]semslam[/]"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[fps]}"), TimeRemainingColumn(), console=console, transient=True) as prog:
        task = prog.add_task("run", total=None, fps="")
        import time

        t0 = time.perf_counter()

        def progress(i: int, n: int) -> None:
            el = time.perf_counter() - t0
            prog.update(task, completed=i, total=n, fps=f"{i / el:.1f} fr/s" if el > 0 else "")

        def on_live(url: str) -> None:
            what = {"serve": "serving the live web viewer at", "spawn": "streaming live to the spawned viewer at"}.get(cfg.recording.live, "streaming live to")
            console.print(f"{what} {escape(url)}", soft_wrap=True, highlight=False)

        return runner.run(cfg, progress=progress, resume=resume, on_live=on_live)


def _print_summary(summary) -> None:
    m = summary.metrics
    t = Table(title=f"results: {summary.out_dir}", show_header=False)
    for key in ("frames", "frames_skipped", "fps", "ate_rmse_m", "rpe_trans_m", "rpe_rot_deg", "mask_f1", "mask_iou", "map_points"):
        if key in m:
            v = m[key]
            t.add_row(key, f"{v:.4f}" if isinstance(v, float) else str(v))
    out_console.print(t)
    if summary.interrupted:
        console.print("[yellow]interrupted: partial results written[/]")


@app.command()
def synth(
    out_dir: Path = typer.Argument(..., help="Folder to write (TUM layout plus masks/, labels/, instances/)."),
    frames: int = typer.Option(120, "--frames", "-n"),
    seed: int = typer.Option(0, "--seed"),
    width: int = typer.Option(640, "--width"),
    height: int = typer.Option(480, "--height"),
    people: int = typer.Option(2, "--people"),
    loop: bool = typer.Option(False, "--loop", help="Camera path returns to its start."),
    background: Optional[Path] = typer.Option(None, "--background", help="Composite movers into this real static TUM folder."),
    background_stride: int = typer.Option(1, "--background-stride", help="Compositing: every n-th frame of the background folder (a faster camera)."),
    mover_distance: Optional[str] = typer.Option(None, "--mover-distance", help="Compositing: 'MIN,MAX' metres ahead of the first view."),
    fmt: str = typer.Option("tum", "--format", help="tum (folder with masks/, labels/, instances/), ros1 (.bag) or ros2 (bag folder)."),
    storage: str = typer.Option("sqlite3", "--storage", help="ROS2 bag storage: sqlite3 or mcap."),
) -> None:
    """Write a synthetic dynamic sequence with ground truth, as a TUM folder or a ROS bag."""
    setup_logging(False)
    from rich.progress import Progress

    from semslam.apps.export_tum import export_tum
    from semslam.config import SyntheticOptions, validate_options
    from semslam.sim import SyntheticSequence

    with user_errors():
        try:
            md = tuple(float(x) for x in mover_distance.split(",")) if mover_distance else None
        except ValueError:
            raise SemslamError(f"--mover-distance {mover_distance!r}: expected MIN,MAX in metres") from None
        options = dict(
            seed=seed, frames=frames, width=width, height=height, people=people, loop=loop, background=str(background) if background else None, background_stride=background_stride, mover_distance=md
        )
        opts = validate_options(SyntheticOptions, options, "synth")
        seq = SyntheticSequence(opts)
        if fmt not in ("tum", "ros1", "ros2"):
            raise SemslamError(f"--format {fmt!r}: expected tum, ros1 or ros2")
        if fmt == "tum":
            with Progress(console=console, transient=True) as prog:
                task = prog.add_task("rendering", total=len(seq))
                export_tum(seq, out_dir, progress=lambda i, n: prog.update(task, completed=i, total=n))
        else:
            from semslam.apps.export_bag import write_bag

            with console.status(f"writing {fmt} bag ({len(seq)} frames)"):
                write_bag(seq, out_dir, fmt=fmt, storage=storage)
    out_console.print(f"wrote {len(seq)} frames to {out_dir}")


@app.command("eval")
def eval_cmd(
    traj: Path = typer.Argument(..., help="Estimated trajectory (TUM format)."),
    gt: Path = typer.Argument(..., help="Ground-truth trajectory (TUM format)."),
    delta: float = typer.Option(1.0, "--delta", help="RPE step in seconds."),
    max_diff: float = typer.Option(0.02, "--max-diff", help="Timestamp association tolerance (s)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """ATE (SE(3) Umeyama-aligned RMSE) and RPE of TRAJ against GT."""
    from semslam.eval import check_positive, evaluate_files

    with user_errors():
        check_positive("--delta", delta)
        check_positive("--max-diff", max_diff)
        res = evaluate_files(traj, gt, delta_s=delta, max_diff_s=max_diff)
    if as_json:
        out_console.print_json(json.dumps(res))
        return
    t = Table(title=f"{traj.name} vs {gt.name}")
    t.add_column("metric")
    t.add_column("value", justify="right")
    units = {"ate_rmse_m": "m", "ate_mean_m": "m", "ate_max_m": "m", "rpe_trans_m": f"m per {res.get('rpe_delta_s', delta):.2f} s", "rpe_rot_deg": f"deg per {res.get('rpe_delta_s', delta):.2f} s"}
    for k, v in res.items():
        t.add_row(k, f"{v:.4f} {units.get(k, '')}".strip() if isinstance(v, float) else str(v))
    out_console.print(t)


@app.command()
def plugins(as_json: bool = typer.Option(False, "--json"), plugin: List[str] = typer.Option([], "--plugin", "-p")) -> None:
    """List every loaded plugin: version, the components it registers, and its hooks."""
    from semslam.registry import get_plugin_manager, plugin_table

    with user_errors():
        rows = plugin_table(get_plugin_manager(plugin))
    if as_json:
        out_console.print_json(json.dumps(rows))
        return
    t = Table(title="semslam plugins")
    for col in ("plugin", "version", "components", "hooks"):
        t.add_column(col, overflow="fold")
    for r in rows:
        t.add_row(r["plugin"], r["version"], "\n".join(r["components"]), "\n".join(h.removeprefix("semslam_") for h in r["hooks"]))
    out_console.print(t)


@app.command("config")
def config_cmd(config: Optional[Path] = typer.Option(None, "--config", "-c")) -> None:
    """Print the effective configuration (defaults, SEMSLAM_* environment, and --config) as YAML."""
    from semslam.config import build_config

    with user_errors():
        out_console.print(build_config(config).to_yaml(), highlight=False)


#: the applications' own command modules: each has ``register(app: typer.Typer) -> None``
COMMAND_MODULES = ("semslam.apps.cli_view", "semslam.apps.cli_compare", "semslam.apps.cli_datasets")


def mount_commands(cli: typer.Typer, pm=None) -> None:
    """The applications' commands, then those that plugins add (``semslam_register_commands``;
    ``pm``: a plugin manager, by default every installed plugin)."""
    import importlib
    import logging

    from semslam.registry import get_plugin_manager

    for mod in COMMAND_MODULES:
        importlib.import_module(mod).register(cli)
    if pm is None:
        try:
            pm = get_plugin_manager()
        except SemslamError as e:  # a broken plugin must not take the whole command line down
            logging.getLogger("semslam").warning("plugin commands not loaded: %s", e)
            return
    pm.hook.semslam_register_commands(cli=cli)


mount_commands(app)


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        console.print("[yellow]interrupted[/]")
        sys.exit(130)


if __name__ == "__main__":
    main()
