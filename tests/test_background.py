# SPDX-License-Identifier: MIT
"""edge.background: the model of the empty scene, foreground without speckle, the subject's
rectangle, and the model file."""

from __future__ import annotations

import numpy as np
import pytest

import edge_scenes as sc
from edge.background import (KIND, BackgroundModel, bounding_rect, build_background, build_background_occupied,
                             changing, clean, foreground, load_background, save_background, thresholds)
from edge.blobs import Perception, TrackerConfig, find_subject, resize_to
from edge.colour import classify
from hal.errors import ConfigError


def test_mean_and_spread_are_per_pixel_and_channel():
    rng = np.random.default_rng(1)
    base = rng.integers(20, 230, (12, 16, 3))
    frames = [np.clip(base + rng.normal(0, 3, base.shape), 0, 255).astype(np.uint8) for _ in range(200)]
    model = build_background(iter(frames), camera="test://")
    stack = np.stack(frames).astype(np.float64)
    assert model.size == (16, 12) and model.frames == 200 and model.camera == "test://"
    assert model.mean.dtype == np.float32 and model.spread.shape == (12, 16, 3)
    np.testing.assert_allclose(model.mean, stack.mean(axis=0), atol=1e-3)
    np.testing.assert_allclose(model.spread, stack.std(axis=0), atol=1e-3)
    assert 2.5 < float(np.median(model.spread)) < 3.5


def test_build_rejects_too_few_or_mismatched_frames():
    img = np.zeros((4, 4, 3), np.uint8)
    with pytest.raises(ValueError, match="at least 2"):
        build_background([img])
    with pytest.raises(ValueError, match="frame 1"):
        build_background([img, np.zeros((4, 5, 3), np.uint8)])
    with pytest.raises(ValueError, match="uint8"):
        build_background([img.astype(np.float32)] * 2)


def test_threshold_rule_is_k_sigma_with_a_floor():
    mean = np.zeros((2, 2, 3), np.float32)
    spread = np.array([[[0, 1, 2], [3, 4, 5]], [[6, 7, 8], [9, 10, 70]]], np.float32)
    thr = thresholds(BackgroundModel(mean, spread, 5), k_sigma=4.0, floor_dn=12.0)
    np.testing.assert_array_equal(thr, np.clip(np.ceil(np.maximum(4 * spread, 12)), 0, 255))
    # foreground: strictly above the threshold, on any channel
    img = np.zeros((2, 2, 3), np.uint8)
    img[0, 0, 2] = 12
    img[0, 1, 0] = 13
    fg = foreground(img, np.zeros_like(img), thr)
    assert fg.tolist() == [[0, 255], [0, 0]]


def test_resized_model_keeps_the_capture_size_file_independent():
    model = sc.background(1)
    assert model.size == (640, 480)
    small = model.resized(320, 240)
    assert small.size == (320, 240) and small.frames == model.frames
    assert model.resized(640, 480) is model
    np.testing.assert_allclose(small.mean[10, 10], model.mean[20:22, 20:22].mean(axis=(0, 1)), atol=1e-3)


@pytest.mark.parametrize("noise, k_sigma, floor", [(2.0, None, None), (6.0, None, None), (6.0, 1.2, 0.0)])
def test_no_speckle_on_empty_room_frames(noise, k_sigma, floor):
    """Over 120 fresh noisy frames of the empty room (other noise draws than the model's), the
    cleaned foreground at the processing size is empty and there is no subject rectangle: with
    the default thresholds (where even the raw mask stays empty), and with thresholds lowered
    until sensor noise leaves thousands of raw foreground pixels a frame, all removed by the
    clean-up."""
    cfg = TrackerConfig()
    if k_sigma is not None:
        cfg = TrackerConfig(background_k_sigma=k_sigma, background_floor_dn=floor)
    for cam_index in (0, 3):
        cam = sc.camera(cam_index, performer="off", noise=noise)
        model = build_background([cam.render(seq).image for seq in range(30)])
        small = model.resized(320, 240)
        thr, mean = thresholds(small, cfg.background_k_sigma, cfg.background_floor_dn), small.mean_u8()
        worst_raw = 0
        for seq in range(1000, 1120):
            image = resize_to(cam.render(seq).image, (320, 240))
            fg = foreground(image, mean, thr)
            worst_raw = max(worst_raw, int(np.count_nonzero(fg)))
            assert np.count_nonzero(clean(fg, cfg.clean_px)) == 0, (cam_index, noise, seq)
            assert bounding_rect(fg, cfg.clean_px, cfg.rect_margin_px) is None
        cam.close()
        print(f"camera {cam_index}, noise {noise} DN, k {cfg.background_k_sigma}, floor {cfg.background_floor_dn} DN: "
              f"at most {worst_raw} raw foreground pixels before clean-up, 0 after")
        if k_sigma is not None:
            assert worst_raw > 1000        # the clean-up had work to do


def test_subject_rectangle_contains_the_truth_labels():
    """The performer's rectangle (processing size, mapped to calibrated pixels) contains the
    bounding box of every labelled pixel, on every camera, for both motions."""
    checked = 0
    for cam_index in sc.CAMERAS:
        per = sc.perception(cam_index)
        s = 640 / 320
        for motion in sc.MOTIONS:
            cam = sc.camera(cam_index, motion)
            for seq in range(0, 300, 15):
                frame = cam.render(seq)
                labels = frame.meta["truth"].labels
                ys, xs = np.nonzero(labels)
                _, rect = find_subject(resize_to(frame.image, (320, 240)), per)
                assert rect is not None
                x, y, w, h = rect
                box = (x * s, y * s, (x + w) * s, (y + h) * s)       # calibrated pixel edges
                assert box[0] <= xs.min() and xs.max() + 1 <= box[2], (cam_index, motion, seq, rect)
                assert box[1] <= ys.min() and ys.max() + 1 <= box[3], (cam_index, motion, seq, rect)
                checked += 1
            cam.close()
    assert checked == 4 * 2 * 20


def test_save_load_round_trip(tmp_path):
    model = sc.background(2)
    path = tmp_path / "cam2-background.npz"
    save_background(model, path)
    back = load_background(path)
    assert back.size == model.size and back.frames == model.frames and back.camera == model.camera
    np.testing.assert_array_equal(back.mean, model.mean)
    np.testing.assert_array_equal(back.spread, model.spread)
    assert [p.name for p in tmp_path.iterdir()] == ["cam2-background.npz"]     # no temporary left behind


def _one_line_naming(exc: pytest.ExceptionInfo, path) -> str:
    text = str(exc.value)
    assert "\n" not in text and str(path) in text, text
    return text


def test_load_errors_name_the_file(tmp_path):
    missing = tmp_path / "none.npz"
    with pytest.raises(ConfigError) as e:
        load_background(missing)
    assert "not found" in _one_line_naming(e, missing)

    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"PK\x03\x04 this is not a zip archive at all")
    with pytest.raises(ConfigError) as e:
        load_background(corrupt)
    _one_line_naming(e, corrupt)

    text = tmp_path / "colours.toml"
    text.write_text('kind = "blobcap-colours"\n', encoding="utf-8")
    with pytest.raises(ConfigError) as e:
        load_background(text)
    _one_line_naming(e, text)

    other = tmp_path / "other.npz"
    np.savez(other, data=np.zeros(3))
    with pytest.raises(ConfigError) as e:
        load_background(other)
    assert "not a blobcap background" in _one_line_naming(e, other)

    model = BackgroundModel(np.zeros((4, 4, 3), np.float32), np.ones((4, 4, 3), np.float32), 3)
    future = tmp_path / "future.npz"
    np.savez(future, kind=np.array(KIND), version=np.int64(99), width=np.int64(4), height=np.int64(4),
             frames=np.int64(3), camera=np.array(""), mean=model.mean, spread=model.spread)
    with pytest.raises(ConfigError) as e:
        load_background(future)
    assert "version 99" in _one_line_naming(e, future)

    wrong = tmp_path / "wrong-size.npz"
    np.savez(wrong, kind=np.array(KIND), version=np.int64(1), width=np.int64(8), height=np.int64(4),
             frames=np.int64(3), camera=np.array(""), mean=model.mean, spread=model.spread)
    with pytest.raises(ConfigError) as e:
        load_background(wrong)
    _one_line_naming(e, wrong)

    with pytest.raises(ConfigError) as e:
        load_background(tmp_path)
    _one_line_naming(e, tmp_path)


# -- the scene with the performer in it --------------------------------------------------------

def _occupied_frames(motion: str, camera: int, n: int = 40, seconds: float = 20.0):
    from hal.sim.world import World

    world = World.from_url(f"sim://?motion={motion}")
    r = world.renderer(camera)
    rendered = [r.render(world.solids(t), t, k) for k, t in enumerate(np.linspace(0.0, seconds, n))]
    empty = np.stack([r.render(None, 0.0, k)[0] for k in range(8)]).astype(np.float64).mean(axis=0)
    return rendered, empty


@pytest.mark.parametrize("motion, camera", [("exercise", 1), ("walk", 0), ("kick", 3)])
def test_an_occupied_scene_gives_the_empty_room_where_the_performer_moved_and_names_the_rest(motion, camera):
    """Built from 40 frames over 20 s with the performer always in view: 96 % of the image or
    more is modelled, and there 98 % of pixels or more are within 8 DN of the empty room
    (measured: 98.2–99.7 %); the performer's still parts are `unseen` (3.5–3.9 %), and always
    foreground for the tracker."""
    rendered, empty = _occupied_frames(motion, camera)
    result = build_background_occupied([img for img, _ in rendered])
    m = result.model
    assert m.unseen is not None and result.doubtful is None
    seen = ~m.unseen
    assert seen.mean() > 0.96
    err = np.abs(m.mean - empty).max(axis=2)
    assert (err[seen] <= 8).mean() > 0.98
    # Unseen pixels are foreground in every frame, through the tracker's own stage.
    p = Perception.prepare(m, _colours_for(rendered), TrackerConfig(), m.size, m.size)
    fg, _ = find_subject(rendered[0][0], p)
    assert (fg[m.unseen] == 255).all()
    # The plain average of the same frames says the scene was not empty.
    plain = build_background([img for img, _ in rendered])
    assert changing(plain).mean() > 0.01


def test_with_a_colour_model_the_still_body_parts_that_leaked_into_the_model_are_doubtful():
    rendered, empty = _occupied_frames("idle", 2)
    colours = _colours_for(rendered)          # skin, sock, shirt and trousers: the performer's clothes
    result = build_background_occupied([img for img, _ in rendered],
                                       looks_like_performer=lambda im: classify(colours, im) > 0)
    m, doubtful = result.model, result.doubtful
    leak = ~m.unseen & (np.abs(m.mean - empty).max(axis=2) > 8)
    assert leak.mean() > 0.005                          # idle: the body barely moves (2.5 % measured)
    assert (doubtful & leak).sum() > 0.85 * leak.sum()  # nearly all of it is flagged (93 % measured)
    assert (doubtful & ~leak).mean() < 0.01             # and little of the true background (0.6 %)


def test_the_empty_room_is_not_reported_as_changing():
    from hal.sim.world import World

    r = World.from_url("sim://?performer=off").renderer(0)
    assert changing(build_background([r.render(None, 0.0, k)[0] for k in range(20)])).mean() < 0.001


def test_the_unseen_mask_round_trips_and_resizes_towards_foreground(tmp_path):
    mean = np.full((4, 6, 3), 100, np.float32)
    unseen = np.zeros((4, 6), bool)
    unseen[1, 1] = True
    m = BackgroundModel(mean, np.ones_like(mean), 5, "sim://", unseen)
    save_background(m, tmp_path / "bg.npz")
    back = load_background(tmp_path / "bg.npz")
    assert np.array_equal(back.unseen, unseen)
    assert back.resized(3, 2).unseen.sum() == 1         # a half-unseen pixel is unseen
    assert load_background_without_unseen(tmp_path).unseen is None


def load_background_without_unseen(tmp_path):
    m = BackgroundModel(np.zeros((2, 2, 3), np.float32), np.zeros((2, 2, 3), np.float32), 2)
    save_background(m, tmp_path / "plain.npz")
    return load_background(tmp_path / "plain.npz")


def _colours_for(rendered):
    from edge.colour import label_samples, learn

    samples: dict[str, list] = {}
    for img, truth in rendered[:5]:
        for k, v in label_samples(img, truth.labels).items():
            samples.setdefault(k, []).append(v)
    return learn(samples)
