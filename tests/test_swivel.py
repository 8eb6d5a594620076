# SPDX-License-Identifier: MIT
"""host.bench.swivel and `blobcap-host swivel`: the paper's 5.1(b) study on real mocap."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from hal.errors import ConfigError
from host.cli import app
from host.bench.swivel import VICON_CSV, load_vicon_arm, read_vicon_csv, run_study, study_limb

runner = CliRunner()


def test_vicon_markers_searched_swivel_reaches_the_segment_length_floor(shared_data):
    """real-data.md §B: the measured swivel with constant median lengths leaves a median elbow
    error of ≈ 18 mm (95 % ≈ 31 mm); any constant swivel does worse."""
    track = load_vicon_arm(shared_data / VICON_CSV[0])
    assert len(track.root_m) == 551                                 # frames with every marker present
    r = study_limb(track)
    assert r["link1_m"] == pytest.approx(0.310, abs=0.002) and r["link2_m"] == pytest.approx(0.259, abs=0.002)
    s, dc, bc = r["searched"], r["default_constant"], r["best_constant"]
    assert 15.0 < s["median_mm"] < 21.0 and 26.0 < s["p95_mm"] < 36.0, s
    assert s["mean_mm"] < bc["mean_mm"] <= dc["mean_mm"]
    assert s["median_mm"] < bc["median_mm"] and s["median_mm"] < dc["median_mm"]
    # The searched swivel is continuous: no frame-to-frame jumps.
    assert r["searched_swivel"]["jumps"] == 0 and r["searched_swivel"]["step_max_deg"] < 10.0


def test_vicon_csv_gaps_are_nan_and_frames_with_gaps_are_skipped(shared_data):
    rate, m = read_vicon_csv(shared_data / VICON_CSV[0])
    assert rate == 100.0 and m["STYLu"].shape == (580, 3)
    assert np.isnan(m["STYLu"]).any(axis=1).sum() >= 29              # SOURCE.md: STYLu has 29 missing frames
    track = load_vicon_arm(shared_data / VICON_CSV[0])
    assert np.isfinite(track.mid_m).all() and np.isfinite(track.torso_frames).all()
    # The instrumented arm is the right one: the acromion is on the thorax frame's +x side of the
    # sternum, and the frame's z is up (the lab's +z).
    sternum = m["STER"][track.frame_index] / 1000.0
    rel = np.einsum("fji,fj->fi", track.torso_frames, track.root_m - sternum)
    assert np.median(rel[:, 0]) > 0.1
    assert np.median(track.torso_frames[:, 2, 2]) > 0.9


def test_vicon_csv_reader_rejects_other_files(tmp_path):
    bad = tmp_path / "x.csv"
    bad.write_text("Frame,Sub Frame\n1,0\n")
    with pytest.raises(ConfigError, match="Trajectories"):
        read_vicon_csv(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        read_vicon_csv(tmp_path / "absent.csv")


def test_missing_data_folder_is_one_line_error(tmp_path):
    with pytest.raises(ConfigError, match="real data folder"):
        run_study(tmp_path / "nowhere")
    proc = subprocess.run([sys.executable, "-c", "from host.cli import main; main()", "swivel", "--data",
                           str(tmp_path / "nowhere")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and str(tmp_path / "nowhere") in lines[0] and "BLOBCAP_SHARED_DATA" in lines[0]


def test_swivel_command_json_on_a_partial_folder(shared_data, tmp_path):
    (tmp_path / "upper-limb-c3d").mkdir()
    (tmp_path / VICON_CSV[0]).symlink_to(shared_data / VICON_CSV[0])
    result = runner.invoke(app, ["swivel", "--data", str(tmp_path), "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)                                   # exactly one JSON object
    assert [a["clip"] for a in out["limbs"]] == ["Vicon upper limb"]
    assert "cmu-bvh/14_14.bvh" in out["missing"]
    table = runner.invoke(app, ["swivel", "--data", str(tmp_path)])
    assert table.exit_code == 0 and "Vicon upper limb" in table.stdout and "missing (skipped)" in table.stdout


def test_whole_study_on_every_clip(shared_data):
    out = run_study(shared_data)
    assert not out["missing"]
    rows = {(a["clip"], a["limb"]): a for a in out["limbs"]}
    assert len(rows) == 13
    for (clip, limb), a in rows.items():
        if clip != "Vicon upper limb":
            # Exact skeletons: the searched swivel rebuilds the elbow / knee to rounding.
            assert a["searched"]["mean_mm"] < 1e-6, (clip, limb)
        assert a["searched"]["mean_mm"] <= a["best_constant"]["mean_mm"] <= a["default_constant"]["mean_mm"] + 1e-9
        assert a["searched_swivel"]["jumps"] == 0, (clip, limb)
    # The classic "down" zero wraps where legs hang straight down; ours does not.
    assert rows[("CMU 131_01", "right_leg")]["down_reference_swivel"]["jumps"] > 0
    assert Path(out["data"]) == shared_data
