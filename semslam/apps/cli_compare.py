"""``semslam compare``: mounted on the main CLI by :mod:`semslam.apps.cli`."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer


def register(app: typer.Typer) -> None:
    app.command("compare")(compare_cmd)


def compare_cmd(
    sources: List[str] = typer.Argument(..., help="One or more sources: TUM folders, bags, or 'synthetic'."),
    detectors: str = typer.Option("none,oracle,lk_vibe", "--detectors", "-d", help="Detector sets, comma separated; join fused detectors with '+' (e.g. none,lk_vibe,lk_vibe+yolact)."),
    odometry: str = typer.Option("open3d", "--odometry", "-o", help="Odometry backends, comma separated."),
    frames: Optional[int] = typer.Option(None, "--frames", "-n", help="Process at most N frames of every source."),
    out: Optional[Path] = typer.Option(None, "--out", help="Comparison folder (default: a new folder under recordings/)."),
    jobs: int = typer.Option(1, "--jobs", "-j", min=1, help="Runs in parallel (worker processes or Ray tasks)."),
    repeat: int = typer.Option(
        1,
        "--repeat",
        "-r",
        min=1,
        help="Run every combination N times (each in OUT/<source>/<detectors>__<odometry>/repeat-K/); the tables give the median and min–max, the plots and comparison.rrd the median run.",
    ),
    executor: str = typer.Option("local", "--executor", help="local (this process, or a process pool with --jobs > 1) or ray."),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", help="Ray cluster address (default: start a local Ray)."),
    writers: Optional[str] = typer.Option(None, "--writers", help="Map writers for every run, comma separated ('' for none; default: the config's)."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML config applied to every run."),
    plugin: List[str] = typer.Option([], "--plugin", "-p", help="Extra plugin module (dotted name or .py file); repeatable."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Synthetic source: scene seed."),
    no_record: bool = typer.Option(False, "--no-record", help="Write no recording.rrd per run and no comparison.rrd."),
    keep_frames: bool = typer.Option(False, "--keep-frames", help="Keep the shared frame cache (OUT/.frames) used by worker processes."),
    deterministic: bool = typer.Option(False, "--deterministic", help="Every run repeats exactly (Open3D on one thread per run; ORB-SLAM3 still varies)."),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Run every SOURCE × detector set × odometry combination on the same frames and compare them.

    Writes OUT/<source>/<detectors>__<odometry>/ per run, and comparison.md, comparison.csv,
    trajectories.png, errors.png and comparison.rrd (every run as its own entity subtree).
    With --repeat N every combination runs N times: comparison.csv keeps every run, the tables
    give per cell the median and (min–max), the plots and comparison.rrd show the median run.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from semslam.apps.cli_common import console, out_console, setup_logging, user_errors
    from semslam.apps.compare import aggregate_rows, compare, format_spread
    from semslam.pipeline import default_out_dir

    setup_logging(verbose)
    out_dir = out or default_out_dir().with_name(default_out_dir().name.replace("run-", "compare-"))
    overrides: dict = {}
    if seed is not None:
        overrides["synthetic"] = {"seed": seed}
    if deterministic:
        overrides["deterministic"] = True
    wr = None if writers is None else [w.strip() for w in writers.split(",") if w.strip()]
    with user_errors():
        with Progress(TextColumn("[bold]compare[/]"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), console=console, transient=True) as prog:
            task = prog.add_task("", total=None)

            def progress(msg: str, done: int, total: int) -> None:
                prog.update(task, completed=done, total=total, description=msg)

            res = compare(
                sources,
                detectors,
                odometry,
                out_dir,
                frames=frames,
                jobs=jobs,
                repeat=repeat,
                executor=executor,
                ray_address=ray_address,
                config_file=config,
                plugins=plugin,
                writers=wr,
                record=not no_record,
                keep_frames=keep_frames,
                progress=progress,
                **overrides,
            )
    for src in dict.fromkeys(r["source"] for r in res.rows):
        t = Table(title=f"{src}")
        cols = ["detectors", "odometry", "ate_rmse_m", "rpe_trans_m", "rpe_rot_deg", "mask_f1", "mask_iou", "fps", "cpu_ms_per_frame", "peak_rss_mb"]
        rows = [r for r in res.rows if r["source"] == src]
        cols = [c for c in cols if not (c.startswith("mask_") and all(r.get(c) is None for r in rows))]
        for c in cols:
            t.add_column(c, justify="left" if c in ("detectors", "odometry") else "right")
        if res.repeats > 1:
            for g in aggregate_rows(rows):
                cells = [str(g[c]) if c in ("detectors", "odometry") else format_spread(g[c], "{:.4f}" if c != "peak_rss_mb" else "{:.0f}") for c in cols]
                if g["status"] != "ok":
                    cells[0] = f"[red]{cells[0]} ({g['status']})[/]"
                t.add_row(*cells)
            out_console.print(t)
            continue
        for r in rows:
            cells = []
            for c in cols:
                v = r.get(c)
                cells.append("–" if v is None else (f"{v:.4f}" if isinstance(v, float) else str(v)))
            if r["status"] != "ok":
                cells[0] = f"[red]{cells[0]} ({r['status']})[/]"
            t.add_row(*cells)
        out_console.print(t)
    out_console.print(f"comparison written to {res.out_dir} ({', '.join(p.name for p in res.files)})")
    failed = [r for r in res.rows if r["status"] == "failed"]
    for r in failed:
        which = f" repeat {r['repeat']}" if res.repeats > 1 else ""
        console.print(f"[red]failed:[/] {r['source']}/{r['detectors']}__{r['odometry']}{which}: {r['error']}")
    if res.interrupted:
        console.print("[yellow]interrupted: the comparison covers the runs finished so far[/]")
        raise typer.Exit(130)
    if failed:
        raise typer.Exit(1)
