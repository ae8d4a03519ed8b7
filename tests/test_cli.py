"""CLI smoke tests through typer's runner (the real commands, real files)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from semslam.apps.cli import app
from semslam.trajectory import write_trajectory

from .conftest import helix_poses

runner = CliRunner()


def test_eval_command(tmp_path):
    t = np.arange(40) / 20.0
    gt = helix_poses(t)
    est = [g.copy() for g in gt]
    for e in est:
        e[0, 3] += 0.02
    write_trajectory(tmp_path / "e.tum", t, est)
    write_trajectory(tmp_path / "g.tum", t, gt)
    r = runner.invoke(app, ["eval", str(tmp_path / "e.tum"), str(tmp_path / "g.tum"), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["ate_rmse_m"] < 1e-4
    r = runner.invoke(app, ["eval", str(tmp_path / "e.tum"), str(tmp_path / "missing.tum")])
    assert r.exit_code == 2 and "missing.tum" in r.output


def test_plugins_command_lists_builtins():
    r = runner.invoke(app, ["plugins", "--json"])
    assert r.exit_code == 0, r.output
    rows = {row["plugin"]: row for row in json.loads(r.output)}
    assert {"detector:lk_vibe", "detector:lk_vibe_rgbd"} <= set(rows["lk_vibe"]["components"])
    assert "odometry:open3d" in rows["open3d_odometry"]["components"]


def test_run_unknown_detector_lists_installed(tmp_path):
    r = runner.invoke(app, ["run", "synthetic", "--detector", "nope", "--out", str(tmp_path / "x"), "--frames", "2"])
    assert r.exit_code == 2
    assert "unknown detector 'nope'" in r.output and "lk_vibe" in r.output


def test_run_missing_source_is_named(tmp_path):
    r = runner.invoke(app, ["run", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "nowhere" in r.output


def test_synth_writes_a_tum_folder_and_a_bag(tmp_path):
    r = runner.invoke(app, ["synth", str(tmp_path / "seq"), "--frames", "3", "--width", "96", "--height", "72"])
    assert r.exit_code == 0, r.output
    assert len((tmp_path / "seq" / "rgb.txt").read_text().split("\n")) >= 3
    assert len(list((tmp_path / "seq" / "masks").glob("*.png"))) == 3
    r = runner.invoke(app, ["synth", str(tmp_path / "seq.bag"), "--frames", "3", "--width", "96", "--height", "72", "--format", "ros1"])
    assert r.exit_code == 0, r.output
    from semslam.datasets.rosbag import RosbagSequence

    assert len(RosbagSequence(tmp_path / "seq.bag")) == 3


def test_config_command_prints_effective_yaml(tmp_path, monkeypatch):
    monkeypatch.setenv("SEMSLAM_FUSION__DILATE_PX", "9")
    r = runner.invoke(app, ["config"])
    assert r.exit_code == 0 and "dilate_px: 9" in r.output


@pytest.mark.parametrize(
    "args, named",
    [
        (["yolact", "info", "no-such-weights.pt"], "no-such-weights.pt"),
        (["vocab", "check", "no-such-vocab.txt"], "no-such-vocab.txt"),
        (["plots", "no-such-run"], "no-such-run"),
    ],
)
def test_every_command_group_reports_user_errors_the_same_way(args, named):
    r = runner.invoke(app, args)
    assert r.exit_code == 2, r.output
    assert "error:" in r.output and named in r.output and "Traceback" not in r.output
