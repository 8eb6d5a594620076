# SPDX-License-Identifier: MIT
"""The wheel a non-editable `pip install .` builds holds every module and data file of the checkout."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile

from helpers import REPO

DATA = {"host/space/console/page.html", "host/space/console/vendor/three.min.js",
        "host/space/console/vendor/three.LICENSE", "host/models/swivel.toml", "host/robot/profiles/op3-xm430.toml",
        "host/robot/profiles/rc17-maestro.toml"}


def test_the_wheel_has_every_module_and_the_package_data(tmp_path):
    # Built from a copy: pip builds in the source tree, and the checkout should not grow build/.
    src = tmp_path / "src"
    shutil.copytree(REPO, src, symlinks=True, ignore=shutil.ignore_patterns(
        ".venv", ".git", "build", "*.egg-info", "__pycache__", ".pytest_cache", ".hypothesis"))
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                           str(tmp_path), str(src)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    (wheel,) = tmp_path.glob("blobcap-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    tracked = subprocess.run(["git", "ls-files", "hal", "edge", "host"], cwd=REPO, capture_output=True, text=True)
    modules = {f for f in tracked.stdout.split() if f.endswith(".py")} or {
        str(p.relative_to(REPO)) for top in ("hal", "edge", "host") for p in (REPO / top).rglob("*.py")}
    assert modules - names == set(), "modules missing from the wheel"
    assert DATA - names == set(), "package data missing from the wheel"
    # Robot profiles in deploy/robots are links to the packaged ones: one copy, the installed one.
    for link in (REPO / "deploy" / "robots").glob("*.toml"):
        assert link.resolve() == (REPO / "host" / "robot" / "profiles" / link.name).resolve()
