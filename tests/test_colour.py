# SPDX-License-Identifier: MIT
"""edge.colour: the paper's colour model (eq. 1–3), its lookup table, training pixels and file."""

from __future__ import annotations

import tomllib

import cv2
import numpy as np
import pytest

import edge_scenes as sc
from edge.colour import (CLASS_PARTS, ColourClass, ColourLUT, ColourModel, classify, diagnose, fit_class, label_samples,
                         learn, load_colours, lut_disagreement, point_pixels, region_pixels, save_colours, take_samples,
                         two_colours)
from hal.errors import ConfigError
from helpers import need_shared


def _curve_pixels(c2, c1, n=4000, noise=0.0, seed=0):
    """N×3 BGR uint8 pixels on the curve (r, g, b) = c2·i² + c1·i, as the paper's eq. 1 writes it."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(30, 170, n)
    rgb = np.outer(t * t, c2) + np.outer(t, c1)
    rgb += rng.normal(0, noise, rgb.shape)
    return np.clip(np.rint(rgb[:, ::-1]), 0, 255).astype(np.uint8)       # to BGR


def test_fit_recovers_the_curve_in_rgb_order():
    """Pixels made in r, g, b from known (R2 G2 B2), (R1 G1 B1), stored BGR: eq. 2 gives them back."""
    c2 = np.array([0.002, 0.0, -0.002])
    c1 = np.array([0.95, 1.0, 1.05])
    # The curve is parameterised by the pixel's own brightness i = (r+g+b)/3, so the
    # generating parameter must be i: choose coefficients with Σc2 = 0 and Σc1 = 3.
    cls = fit_class("skin", _curve_pixels(c2, c1))
    np.testing.assert_allclose(cls.coeffs[0], c2, atol=2e-5)
    np.testing.assert_allclose(cls.coeffs[1], c1, atol=3e-3)
    assert cls.threshold >= 1.0 and cls.i_min < 30 and cls.i_max > 170


def test_threshold_comes_from_the_training_errors():
    c2, c1 = np.array([0.0, 0.0, 0.0]), np.array([1.2, 1.0, 0.8])
    px = _curve_pixels(c2, c1, noise=3.0)
    cls = fit_class("x", px, percentile=99.0, margin=2.0)
    err = ((px[:, ::-1].astype(float) - np.outer(px.astype(float).sum(1) / 3, cls.coeffs[1])
            - np.outer((px.astype(float).sum(1) / 3) ** 2, cls.coeffs[0])) ** 2).sum(1)
    assert cls.threshold == pytest.approx(2.0 * np.percentile(err, 99.0), rel=1e-6)


def test_classify_is_eq3_with_the_relative_error_tie_break():
    # Two classes that both accept a pixel: it goes to the one with the smaller error/threshold.
    warm = ColourClass("warm", ((0, 0, 0), (1.2, 1.0, 0.8)), threshold=400.0)
    grey = ColourClass("grey", ((0, 0, 0), (1.0, 1.0, 1.0)), threshold=100.0)
    model = ColourModel((warm, grey))
    # BGR (90, 100, 110): i = 100; warm model (r,g,b) = (120, 100, 80): error 100+0+100 = 200 -> 0.5;
    # grey model (100, 100, 100): error 100+0+100 = 200 -> 2.0, rejected.
    img = np.array([[[90, 100, 110], [100, 100, 100], [80, 100, 120], [0, 0, 255]]], np.uint8)
    assert classify(model, img).tolist() == [[1, 2, 1, 0]]
    assert model.index("warm") == 1 and model.index("grey") == 2
    with pytest.raises(KeyError):
        model.index("sock")


def test_brightness_range_is_part_of_the_class():
    c = ColourClass("c", ((0, 0, 0), (1.0, 1.0, 1.0)), threshold=50.0, i_min=40.0, i_max=200.0)
    img = np.array([[[30, 30, 30], [100, 100, 100], [220, 220, 220]]], np.uint8)
    assert classify(ColourModel((c,)), img).tolist() == [[0, 1, 0]]


@pytest.mark.parametrize("cam_index", [0, 1])
def test_lut_equals_the_direct_formula_on_simulator_images(cam_index):
    """The default 8-bit table is exact: identical to eq. 3 on every pixel of real frames (and
    on every colour: it is built from the formula over all colours a class can accept). Coarser
    tables differ only by quantisation (documented in edge.colour; measured and printed here)."""
    model = sc.colours(cam_index)
    cam = sc.camera(cam_index, "walk")
    images = [cam.render(seq).image for seq in (40, 140)]
    cam.close()
    for image in images:
        small = cv2.resize(image, (320, 240), interpolation=cv2.INTER_AREA)
        for img in (image, small):
            assert lut_disagreement(model, img, 8) == 0.0
            assert np.array_equal(model.lut(8).classify(img), classify(model, img))
    shares = {}
    for bits in (6, 7):
        lut = model.lut(bits)
        s = 8 - bits
        img = images[0]
        direct = classify(model, img)
        differ = lut.classify(img) != direct
        shares[bits] = float(differ.mean())
        # Every disagreement is quantisation: the table holds eq. 3 at the centre of the
        # pixel's cell (at most half a cell, 2^(s-1) DN per channel, from the pixel), and a class
        # boundary passes between the two.
        centres = ((img[differ] >> s).astype(np.float32) * (1 << s) + ((1 << s) - 1) / 2.0)[None]
        np.testing.assert_array_equal(classify(model, centres)[0], lut.classify(img)[differ])
        assert np.abs(centres[0] - img[differ]).max() <= (1 << s) / 2.0
    print(f"camera {cam_index}: disagreement with eq. 3, 8 bits 0 %, 7 bits {100 * shares[7]:.2f} %, "
          f"6 bits {100 * shares[6]:.2f} % of a 640×480 frame")


def test_learnt_classes_keep_to_their_own_pixels():
    """On the training pixels of every camera: shirt and socks take no other class's pixels and
    lose none to another (≤ 0.5 %); skin and the dark trousers overlap where trousers catch the
    light and skin is in shade (a physical ambiguity of the simulator's lighting that eq. 3
    cannot resolve; the tracker resolves it in space), but neither takes more than 12 % of the
    other's pixels after `learn` has tightened them."""
    worst = 0.0
    for cam_index in sc.CAMERAS:
        samples = sc.training_samples(cam_index)
        model = sc.colours(cam_index)
        assert model.names == tuple(CLASS_PARTS)
        for k, name in enumerate(model.names):
            got = classify(model, np.concatenate(samples[name])[None])[0]
            own = float(np.mean(got == k + 1))
            assert own > 0.8, (cam_index, name, own)
            for m, other in enumerate(model.names):
                if m == k:
                    continue
                share = float(np.mean(got == m + 1))
                if {name, other} == {"skin", "trousers"}:
                    worst = max(worst, share)
                    assert share <= 0.12, (cam_index, name, "->", other, share)
                else:
                    assert share <= 0.005, (cam_index, name, "->", other, share)
    print(f"skin/trousers overlap on the training pixels: at most {100 * worst:.1f} %")


def test_toml_round_trip(tmp_path):
    model = sc.colours(2)
    path = tmp_path / "colours.toml"
    save_colours(model, path)
    text = path.read_text(encoding="utf-8")
    data = tomllib.loads(text)
    assert data["kind"] == "blobcap-colours" and data["version"] == 1
    assert list(data["classes"]) == list(model.names)
    assert "[classes.skin]" in text and "coeffs = [[" in text
    back = load_colours(path)
    assert back.classes == model.classes                        # floats written with repr: bit-identical
    frame = sc.camera(2).render(60).image
    assert np.array_equal(classify(back, frame), classify(model, frame))


def _one_line_naming(exc, path, *words):
    text = str(exc.value)
    assert "\n" not in text and str(path) in text, text
    for w in words:
        assert w in text, text
    return text


def test_load_errors_name_the_file_and_key(tmp_path):
    missing = tmp_path / "none.toml"
    with pytest.raises(ConfigError) as e:
        load_colours(missing)
    _one_line_naming(e, missing, "not found")

    broken = tmp_path / "broken.toml"
    broken.write_text("kind = \n[[", encoding="utf-8")
    with pytest.raises(ConfigError) as e:
        load_colours(broken)
    _one_line_naming(e, broken, "TOML")

    npz = tmp_path / "background.npz"
    np.savez_compressed(npz, mean=np.random.default_rng(0).random((8, 8, 3)))
    with pytest.raises(ConfigError) as e:
        load_colours(npz)
    _one_line_naming(e, npz)

    wrong_kind = tmp_path / "rig.toml"
    wrong_kind.write_text('[cam_00]\nname = "cam_00"\n', encoding="utf-8")
    with pytest.raises(ConfigError) as e:
        load_colours(wrong_kind)
    _one_line_naming(e, wrong_kind, "not a blobcap colour model")

    future = tmp_path / "future.toml"
    future.write_text('kind = "blobcap-colours"\nversion = 7\n[classes.skin]\ncoeffs = [[0,0,0],[1,1,1]]\n'
                      'threshold = 10.0\n', encoding="utf-8")
    with pytest.raises(ConfigError) as e:
        load_colours(future)
    _one_line_naming(e, future, "version 7")

    for body, key in (("coeffs = [[0, 0], [1, 1]]\nthreshold = 10.0\n", "classes.skin"),
                      ("coeffs = [[0,0,0],[1,1,1]]\n", "threshold"),
                      ("coeffs = [[0,0,0],[1,1,1]]\nthreshold = -1.0\n", "threshold"),
                      ("coeffs = [[0,0,0],[1,1,1]]\nthreshold = 10.0\ncolour = 3\n", "colour"),
                      ("coeffs = [[0,0,0],[1,1,1]]\nthreshold = \"big\"\n", "threshold")):
        bad = tmp_path / "bad.toml"
        bad.write_text(f'kind = "blobcap-colours"\nversion = 1\n[classes.skin]\n{body}', encoding="utf-8")
        with pytest.raises(ConfigError) as e:
            load_colours(bad)
        _one_line_naming(e, bad, key)


def test_region_pixels():
    img = np.arange(6 * 8 * 3, dtype=np.uint8).reshape(6, 8, 3)
    px = region_pixels(img, 2, 1, 3, 2)
    assert px.shape == (6, 3)
    np.testing.assert_array_equal(px, img[1:3, 2:5].reshape(-1, 3))
    for bad in ((0, 0, 0, 2), (6, 0, 3, 2), (-1, 0, 2, 2), (0, 5, 2, 2)):
        with pytest.raises(ValueError, match="region"):
            region_pixels(img, *bad)


def test_label_samples_map_parts_to_classes():
    frame = sc.camera(1).render(30)
    got = label_samples(frame.image, frame.meta["truth"].labels)
    assert list(got) == ["skin", "sock", "shirt", "trousers"]
    assert all(len(v) > 100 and v.shape[1] == 3 and v.dtype == np.uint8 for v in got.values())
    # The shirt is blue (BGR: b largest), socks green, skin reddish.
    means = {k: v.astype(float).mean(axis=0) for k, v in got.items()}
    assert means["shirt"][0] > means["shirt"][2]
    assert means["sock"][1] > max(means["sock"][0], means["sock"][2])
    assert means["skin"][2] > means["skin"][0]


def test_take_samples_from_a_recorded_sim_take(tmp_path):
    from hal.take import record

    cam = sc.camera(1, "walk")
    record(cam, tmp_path / "take", frames=3)
    cam.close()
    samples = take_samples(tmp_path / "take")
    assert list(samples) == list(CLASS_PARTS)
    assert all(len(v) == 3 for v in samples.values())
    model = learn(samples)
    assert model.names == tuple(CLASS_PARTS)
    with pytest.raises(ConfigError):
        take_samples(tmp_path / "no-take")


def test_model_and_class_validation():
    with pytest.raises(ValueError, match="coeffs"):
        ColourClass("x", ((1, 2), (3, 4)), 10.0)
    with pytest.raises(ValueError, match="threshold"):
        ColourClass("x", ((0, 0, 0), (1, 1, 1)), 0.0)
    c = ColourClass("x", ((0, 0, 0), (1, 1, 1)), 10.0)
    with pytest.raises(ValueError, match="unique"):
        ColourModel((c, c))
    with pytest.raises(ValueError, match="bits"):
        ColourLUT.build(ColourModel((c,)), 3)
    with pytest.raises(ValueError, match="at least 10"):
        fit_class("x", np.zeros((5, 3), np.uint8))


# -- what a learned model is worth ------------------------------------------------------------

def _shaded(bgr, n=2000, seed=0, light=(1.0, 1.0, 1.0)):
    rng = np.random.default_rng(seed)
    shade = rng.uniform(0.45, 1.0, (n, 1))
    return np.clip(np.array(bgr, float) * np.array(light) * shade + rng.normal(0, 1.5, (n, 3)), 0, 255).astype(np.uint8)


def test_two_colours_in_one_class_are_told_from_one_colour_under_two_lights():
    from hal.sim.world import World

    # The simulator's skin, socks and shirt in the warm key and the cool fill light, front and
    # side cameras: one colour each (measured 1.5-3.9).
    for camera in (0, 3):
        world = World.from_url("sim://?motion=walk")
        r = world.renderer(camera)
        pooled: dict[str, list] = {}
        for k, t in enumerate(np.linspace(0.0, 10.0, 4)):
            image, truth = r.render(world.solids(t), t, k)
            for name, px in label_samples(image, truth.labels).items():
                pooled.setdefault(name, []).append(px)
        for name, px in pooled.items():
            assert two_colours(np.concatenate(px))[1] < 5.0, (camera, name)
    skin = (90, 130, 210)
    cap_and_hands = np.concatenate([_shaded(skin, seed=1), _shaded((200, 170, 40), 1500, seed=3)])
    share, sep = two_colours(cap_and_hands)
    assert sep > 8.0 and abs(share - 1500 / 3500) < 0.02


def test_diagnose_reports_each_class_errors_threshold_and_what_others_take():
    samples = {"skin": [_shaded((90, 130, 210))], "sock": [_shaded((60, 160, 70), seed=4)],
               "shirt": [_shaded((180, 60, 30), seed=5)]}
    model = learn(samples)
    reports = {r.name: r for r in diagnose(model, samples)}
    for name, r in reports.items():
        assert r.pixels == 2000 and r.own > 0.99 and r.two_colours is None
        assert r.error_median_dn2 < r.error_p99_dn2 < r.threshold_dn2
        assert sum(r.taken.values()) == pytest.approx(1.0 - r.own)


def test_the_pose2sim_cap_and_hands_as_one_skin_class_are_two_colours():
    """The issue's case on the real video: 'skin' trained on the cyan swim cap and a hand of the
    Pose2Sim demo (frame 0 of cam01) holds two colours (separation 8.9); each alone does not."""
    video = need_shared("pose2sim-demo/S00_P00_SingleParticipant/S00_P00_T01_BalancingTrial/videos/cam01.mp4")
    cap = cv2.VideoCapture(str(video))
    ok, frame = cap.read()
    cap.release()
    assert ok
    swim_cap, hand = region_pixels(frame, 465, 335, 50, 30), region_pixels(frame, 250, 750, 35, 35)
    assert two_colours(np.concatenate([swim_cap, hand]))[1] > 7.0
    assert two_colours(swim_cap)[1] < 5.0 and two_colours(hand)[1] < 5.0


def test_a_click_takes_the_patch_of_its_colour_through_its_shading_and_not_across_its_edge():
    # Two shaded patches side by side (brightness ramps 0.45-1.0 across each), as in the CLI tests.
    rng = np.random.default_rng(0)
    shade = np.linspace(0.45, 1.0, 60)[None, :, None]
    image = np.zeros((60, 120, 3))
    image[:, :60] = np.array([90.0, 130.0, 210.0]) * shade
    image[:, 60:] = np.array([180.0, 60.0, 30.0]) * shade
    image = np.clip(image + rng.normal(0, 1.5, image.shape), 0, 255).astype(np.uint8)
    got = point_pixels(image, 30, 30, reach_px=200)
    assert 0.95 * 3600 <= len(got) <= 3600                      # the whole left patch, lit and shaded
    assert np.abs(got.astype(float).mean(axis=0) - image[:, :60].reshape(-1, 3).mean(axis=0)).max() < 3
    near = point_pixels(image, 30, 30, reach_px=10)
    assert len(near) <= np.pi * 10 ** 2 + 40                    # within its reach
    with pytest.raises(ValueError, match="outside the 120×60 image"):
        point_pixels(image, 130, 10)
    with pytest.raises(ValueError, match="too dark"):
        point_pixels(np.zeros((20, 20, 3), np.uint8), 5, 5)


def test_a_click_on_the_pose2sim_cap_takes_one_colour():
    """On the real video a click on the cyan cap takes 2575 px of one colour (separation 2.6),
    and a class learned from it needs a threshold of 358 DN², where a rectangle taking the cap
    and a hand as one "skin" needed 2704 (the issue's figure)."""
    video = need_shared("pose2sim-demo/S00_P00_SingleParticipant/S00_P00_T01_BalancingTrial/videos/cam01.mp4")
    cap = cv2.VideoCapture(str(video))
    ok, frame = cap.read()
    cap.release()
    assert ok
    px = point_pixels(frame, 488, 352)
    assert 2000 < len(px) < 3500 and two_colours(px)[1] < 5.0
    assert px.astype(float).mean(axis=0)[2] < 40                # red low: cyan, not the skin around it
    assert fit_class("cap", px).threshold < 500


def _matte(chroma_bgr, brightness, rng):
    """N×3 BGR pixels of one matte colour (chromaticity `chroma_bgr`, summing to 3) at the given
    brightnesses, with ±1 DN of sensor noise."""
    px = np.outer(brightness, chroma_bgr) + rng.integers(-1, 2, (len(brightness), 3))
    return np.clip(np.rint(px), 0, 255).astype(np.uint8)


def test_a_patch_of_nearly_one_brightness_makes_a_class_that_holds_under_other_light():
    """A rectangle inside a uniformly lit cap spans a few DN of brightness: it gives the colour,
    not how it bends with brightness. Its class keeps that colour when the cap catches the light
    (measured on the Pose2Sim demo's cam03: the cap trained over 70-76 DN, lit up to 108 DN
    when the performer leant away; the curved fit lost 85-89 % of it)."""
    rng = np.random.default_rng(3)
    cyan = np.array([1.45, 1.1, 0.45])                       # B, G, R
    patch = _matte(cyan, rng.uniform(70, 76, 2000), rng)
    c = fit_class("cap", patch)
    assert c.coeffs[0] == (0.0, 0.0, 0.0)                     # no curvature fitted to noise
    model = ColourModel((c,))
    lit = _matte(cyan, rng.uniform(60, 150, 2000), rng)       # the same cap, shaded and lit
    assert np.mean(classify(model, lit.reshape(1, -1, 3)) == 1) > 0.97
    other = _matte(np.array([0.6, 1.0, 1.4]), rng.uniform(60, 150, 2000), rng)   # skin-like: refused
    assert np.mean(classify(model, other.reshape(1, -1, 3)) == 1) < 0.01


def test_a_patch_with_its_shading_keeps_the_paper_s_curve():
    rng = np.random.default_rng(4)
    patch = _matte(np.array([0.7, 0.9, 1.4]), rng.uniform(60, 160, 2000), rng)
    c = fit_class("skin", patch)
    assert c.coeffs[0] != (0.0, 0.0, 0.0)
    assert 60 * 0.85 - 4 - 1 < c.i_min < 61 and 159 < c.i_max < 160 * 1.15 + 4 + 1
