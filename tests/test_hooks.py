"""One test per hook, each through a real pipeline run with the fixture plugin tests/plugins/probe.py."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from semslam import hookimpl
from semslam.config import build_config
from semslam.pipeline import Pipeline
from semslam.registry import Registry, get_plugin_manager

from .plugins import probe

PROBE = "tests.plugins.probe"


@pytest.fixture
def calls():
    probe.CALLS.clear()
    yield probe.CALLS
    probe.CALLS.clear()


def _run(tmp_path, observers=(), **kw):
    # the mask guard off: the probe detector's fixed square on a still plane is, rightly, not a mover to it
    opts = dict(
        source="plane",
        detectors=["probe"],
        odometry="probe_odometry",
        writers=["probe_writer"],
        plugins=[PROBE],
        out=tmp_path / "out",
        recording={"enabled": False},
        source_options={"frames": 6},
        guard={"enabled": False},
    )
    opts.update(kw)
    cfg = build_config(**opts)
    return Pipeline(cfg, observers=list(observers)).run()


def _of(calls, name):
    return [v for k, v in calls if k == name]


def test_hook_register_sources():
    reg = Registry(get_plugin_manager([PROBE]))
    assert reg.get("source", "plane").cls is probe.PlaneSource


def test_hook_register_detectors():
    assert Registry(get_plugin_manager([PROBE])).get("detector", "probe").plugin == PROBE


def test_hook_register_odometry():
    assert "probe_odometry" in Registry(get_plugin_manager([PROBE])).names("odometry")


def test_hook_register_map_writers():
    assert "probe_writer" in Registry(get_plugin_manager([PROBE])).names("writer")


def test_hook_run_start(tmp_path, calls):
    _run(tmp_path)
    assert _of(calls, "run_start") == ["plane (6 frames)"]
    assert calls[0][0] == "run_start"


def test_hook_run_end(tmp_path, calls):
    _run(tmp_path)
    assert _of(calls, "run_end") == [6]


def test_hook_segment(tmp_path, calls):
    _run(tmp_path)
    assert _of(calls, "segment") == list(range(6))
    # detect_dynamic ran after segment and saw its instances
    assert all(n == 1 for _, n in _of(calls, "detect"))


def test_hook_detect_dynamic(tmp_path, calls):
    s = _run(tmp_path, detectors=["probe", "oracle", "none"], source_options={"frames": 4})
    assert len(_of(calls, "detect")) == 4
    by_det = s.metrics["mask_scores_by_detector"]
    assert set(by_det) == {"probe", "oracle", "none"}  # every detector's mask collected
    assert by_det["oracle"]["f1"] == 1.0 and by_det["none"]["recall"] == 0.0


def test_hook_fuse_masks(tmp_path, calls):
    class Intersect:
        name = "intersect"

        @hookimpl(tryfirst=True)
        def semslam_fuse_masks(self, frame, masks, ctx):
            out = np.ones(frame.shape, bool)
            for m in masks:
                out &= m.mask
            return out

    s = _run(tmp_path, detectors=["probe", "none"], observers=[Intersect()], fusion={"dilate_px": 0})
    assert all(n == 0 for _, n in _of(calls, "frame_done"))  # intersection with 'none' is empty
    assert s.metrics["mask_recall"] == 0.0
    s2 = _run(tmp_path / "b", detectors=["probe", "none"], fusion={"dilate_px": 0})
    assert s2.metrics["mask_f1"] == 1.0  # the built-in union


def test_default_fuser_confirms_candidate_regions_by_motion():
    from semslam.types import DynamicMask
    from semslam_plugins.fusion import fuse

    shape = (40, 60)
    motion = np.zeros(shape, bool)
    motion[5:15, 5:15] = True  # a moving region another detector found
    seg = np.zeros(shape, bool)
    seg[20:30, 40:50] = True  # a confident person: joins as it is
    near, still, wide = (np.zeros(shape, bool) for _ in range(3))
    near[8:18, 8:18] = True  # an unsure person overlapping the motion: 49 of 100 px
    still[25:35, 5:15] = True  # an unsure person nothing moves in
    wide[8:40, 8:30] = True  # an unsure detection over both: 49 of 704 px move, judged on its own
    cand = near | still
    a = DynamicMask("motion", motion)
    b = DynamicMask("seg", seg | cand, candidates=[near, still, wide])  # on its own it would reject both unsure people
    fused = fuse([a, b], shape, confirm_overlap=0.2)
    assert fused[20:30, 40:50].all() and fused[8:18, 8:18].all() and fused[5:15, 5:15].all()
    assert not fused[25:35, 5:15].any() and not fused[30:40, 20:30].any()
    assert not fuse([a, b], shape, confirm_overlap=0.6)[16:18, 16:18].any()  # 49 % is under 60 %: only the motion remains
    assert np.array_equal(fuse([b], shape, 0.2), b.mask)  # alone: the detector's own verdict
    assert np.array_equal(fuse([a, DynamicMask("x", seg)], shape, 0.2), motion | seg)  # no candidates: the union


def test_hook_estimate_pose(tmp_path, calls):
    _run(tmp_path)
    # the backend never saw a dynamic pixel as static
    assert [leak for _, leak in _of(calls, "estimate_pose")] == [False] * 6


def test_hook_update_map(tmp_path, calls):
    _run(tmp_path, fusion={"dilate_px": 0})
    ups = _of(calls, "update_map")
    assert len(ups) == 6
    assert all(static < probe.W * probe.H for _, static in ups[:3])


def test_hook_frame_done(tmp_path, calls):
    _run(tmp_path)
    assert [i for i, _ in _of(calls, "frame_done")] == list(range(6))


def test_hook_final_trajectory(tmp_path, calls):
    s = _run(tmp_path)
    assert _of(calls, "final_trajectory") == [6]
    lines = [l for l in (s.out_dir / "trajectory.tum").read_text().splitlines() if not l.startswith("#")]
    assert len(lines) == 6 and all(float(l.split()[3]) == pytest.approx(1.0) for l in lines)


def test_hook_write_outputs(tmp_path, calls):
    s = _run(tmp_path)
    assert (s.out_dir / "probe.txt").read_text() == "6\n"
    assert s.out_dir / "probe.txt" in s.files


def test_hook_metrics(tmp_path, calls):
    s = _run(tmp_path)
    assert json.loads((s.out_dir / "metrics.json").read_text())["probe_updates"] == 6


def test_a_plugin_that_raises_is_named_and_results_are_kept(tmp_path, calls):
    from semslam.errors import PluginError

    class Crash:
        name = "crash"

        @hookimpl
        def semslam_frame_done(self, result, ctx):
            if result.frame.index == 3:
                raise ValueError("kaput")

    with pytest.raises(PluginError, match=r"observers.*0\.100000.*kaput"):
        _run(tmp_path, observers=[Crash()])
    out = tmp_path / "out"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 3 and "kaput" in metrics["error"]
    # the frame whose observers failed is not done: three poses, like metrics' frames
    assert len([l for l in (out / "trajectory.tum").read_text().splitlines() if not l.startswith("#")]) == 3


def test_hook_register_commands(tmp_path):
    """A plugin's command joins the command line through the hook; the built-in ``yolact`` and
    ``vocab`` groups arrive the same way (the core names neither)."""
    import typer
    from typer.testing import CliRunner

    from semslam.apps.cli import mount_commands

    plugin = tmp_path / "hello_cmd.py"
    plugin.write_text(
        "import typer\n"
        "from semslam import hookimpl\n\n"
        "@hookimpl\n"
        "def semslam_register_commands(cli):\n"
        "    @cli.command('hello')\n"
        "    def hello(name: str = typer.Argument('world')):\n"
        "        typer.echo(f'hello {name}')\n"
    )
    cli = typer.Typer()
    mount_commands(cli, get_plugin_manager([str(plugin)]))
    res = CliRunner().invoke(cli, ["hello", "semslam"])
    assert res.exit_code == 0, res.output
    assert res.output.strip() == "hello semslam"
    names = {g.name for g in cli.registered_groups}
    assert "yolact" in names
    pm = get_plugin_manager()
    implementers = {pm.get_name(impl.plugin) for impl in pm.hook.semslam_register_commands.get_hookimpls()}
    assert "yolact" in implementers
    cli_source = (Path(__file__).parents[1] / "semslam" / "apps" / "cli.py").read_text()
    assert "semslam_plugins" not in cli_source and "semslam_orbslam3" not in cli_source
