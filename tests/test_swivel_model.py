# SPDX-License-Identifier: MIT
"""The swivel model learned from real motion capture (host.swivel_model): the shipped table, the
script that rebuilds it, and what it buys on real arms it never saw."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hal.errors import ConfigError
from host import swivel_model
from host.body import BodyDims
from host.ik import IKConfig, solve


def test_the_shipped_table_loads_from_the_package_and_is_symmetric():
    model = swivel_model.shipped()
    assert model.arms.shape == model.legs.shape == (35, 2)
    assert {"CMU 14_14", "CMU 131_01", "karate oi-zuki"} <= set(model.trained_on)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(4, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    mirrored = d.copy()
    mirrored[:, 0] *= -1
    mirrored = mirrored[[1, 0, 3, 2]]                       # left ↔ right
    reach = rng.uniform(0.3, 1.0, 4)
    a = model.predict(d, reach)
    b = model.predict(mirrored, reach[[1, 0, 3, 2]])
    assert np.allclose(a, b[[1, 0, 3, 2]], atol=1e-12)      # outward-positive on both sides


def test_the_ik_uses_it_when_asked_and_the_constant_otherwise():
    dims = BodyDims.from_height(1.75)
    blobs = np.array([[0.0, 0.0, 1.62], [-0.45, 0.3, 1.35], [0.5, 0.1, 1.0], [-0.12, 0.0, 0.05], [0.14, 0.05, 0.05],
                      [0.0, 0.0, 1.25]])
    constant = solve(blobs, dims, IKConfig())
    learned = solve(blobs, dims, IKConfig(swivel="learned"))
    assert np.allclose(constant.swivels_rad, IKConfig().swivels)
    assert not np.allclose(learned.swivels_rad, constant.swivels_rad)
    assert np.allclose(learned.joints_m[[3, 4, 5, 6]], constant.joints_m[[3, 4, 5, 6]])   # same roots


def test_a_bad_model_file_is_one_line_naming_it(tmp_path):
    bad = tmp_path / "swivel.toml"
    bad.write_text("model_format = 1\ndegree = 3\narms = [[1.0, 2.0]]\nlegs = [[1.0, 2.0]]\n")
    with pytest.raises(ConfigError, match=r"swivel model .*swivel.toml: coefficients must be 35×2"):
        swivel_model.load(bad)
    with pytest.raises(ConfigError, match="not found"):
        swivel_model.load(tmp_path / "missing.toml")
    with pytest.raises(ValueError, match="IKConfig.swivel"):
        IKConfig(swivel="")


def test_the_committed_table_is_what_the_script_builds_from_the_shared_data(shared_data, tmp_path):
    out = tmp_path / "swivel.toml"
    assert swivel_model.main(["--data", str(shared_data), "--out", str(out)]) == 0
    rebuilt, shipped = swivel_model.load(out), swivel_model.shipped()
    assert np.allclose(rebuilt.arms, shipped.arms, rtol=1e-9, atol=1e-12)
    assert np.allclose(rebuilt.legs, shipped.legs, rtol=1e-9, atol=1e-12)
    assert out.stat().st_size < 100_000


def test_on_a_real_arm_it_never_saw_the_learned_swivel_puts_the_elbow_nearer(shared_data):
    """The Vicon upper-limb markers (real skin markers, another subject, never trained on)."""
    from host.bench.swivel import VICON_CSV, load_vicon_arm

    arm = load_vicon_arm(shared_data / VICON_CSV[0])
    model = swivel_model.shipped()
    learned = np.median(swivel_model._errors_mm(arm, swivel_model.predict_track(model, arm)))
    constant = np.median(swivel_model._errors_mm(arm, float(IKConfig().swivels[arm.limb_index])))
    print(f"\nVicon arm elbow median: learned {learned:.1f} mm, constant {constant:.1f} mm")
    assert learned < 0.8 * constant


def test_leave_one_clip_out_the_model_is_no_worse_than_the_constant_on_average(shared_data):
    rows = swivel_model.evaluate(swivel_model.training_tracks(shared_data))
    model = np.mean([r["model"]["median"] for r in rows])
    constant = np.mean([r["constant"]["median"] for r in rows])
    print(f"\nleave-one-clip-out mean of the elbow/knee medians: model {model:.1f} mm, constant {constant:.1f} mm")
    assert model <= 1.1 * constant
    assert math.isfinite(model)
