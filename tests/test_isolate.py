# SPDX-License-Identifier: MIT
"""The multi-PC rehearsal: `blobcap-host demo --isolate` puts every edge on its own simulated PC
(network and time namespaces, hal.netns); the host syncs their clocks in band and fuses as well as
on one machine."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from helpers import REPO, unprivileged_argv
from hal.errors import HalError
from hal.netns import check_available


def _available() -> str | None:
    try:
        check_available("the isolate rehearsal")
    except HalError as exc:
        return str(exc)
    return None


@pytest.mark.slow
@pytest.mark.skipif(_available() is not None, reason=_available() or "")
def test_edges_on_other_clocks_and_network_stacks_are_synced_and_fused(tmp_path):
    report = tmp_path / "isolate.json"
    proc = subprocess.Popen([sys.executable, "-m", "host.cli", "demo", "--isolate", "--cameras", "3", "--seconds",
                             "4", "--no-console", "--no-table", "--no-render", "--report", str(report),
                             "--workdir", str(tmp_path / "work")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-3000:]
    data = json.loads(report.read_text())
    # Poses were fused; how many a 4 s run gets is the machine's load (68 on a fresh clone beside
    # two other suites), not the clock sync this test is about.
    assert data["isolate"] and data["frames"] > 0
    clocks = data["clock"]
    assert len(clocks) == 3
    true = [c["true_offset_ns"] for c in clocks.values()]
    assert len(set(true)) == 3 and all(abs(t) >= 3_600_000_000_000 for t in true)   # hours, all different
    for cam, c in clocks.items():
        assert c["synced"], cam
        # The host's estimate against the namespace's true offset, on a veth pair of one machine.
        assert abs(c["error_ns"]) <= 200_000, (cam, c)
        assert c["error_at_2s_ns"] is not None and abs(c["error_at_2s_ns"]) <= 200_000, (cam, c)
    # No frame lost to a wrong clock, and the body as accurate as on one machine (the plain demo:
    # head 3.4, hands 5-6, feet 8, torso 12 mm median; figures for the 3-camera arc are a little worse).
    assert data["packets"]["bad_time"] == 0
    e = data["error_mm"]
    assert e["head"]["median"] < 8 and e["left_hand"]["median"] < 12 and e["right_hand"]["median"] < 12
    assert "clock sync, host − edge offset estimated vs true" in stdout
    # Nothing left behind: the namespaces and veths are gone.
    leftovers = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert f"blobcap-{proc.pid}-" not in leftovers


def test_an_unprivileged_isolate_is_one_line_saying_so(tmp_path):
    proc = subprocess.run([*unprivileged_argv(), sys.executable, "-m", "host.cli", "demo", "--isolate", "--seconds",
                           "1", "--no-console", "--workdir", str(tmp_path / "w")],
                          capture_output=True, text=True, cwd="/", timeout=300,
                          env={"PATH": "/usr/sbin:/usr/bin:/sbin:/bin", "PYTHONPATH": str(REPO)})
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert lines[-1].startswith("blobcap-host: error:") and "--isolate needs root" in lines[-1]
