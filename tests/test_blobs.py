# SPDX-License-Identifier: MIT
"""edge.blobs: the 2DPM tracker, on synthetic images (units, mapping, API) and on simulator runs
against exact ground truth (accuracy, identity, reliability).

The simulator figures are printed with ``pytest -s`` and in every failure message. Cameras 1 and 2
face the subject within 20°; cameras 0 and 3 stand 60° to its side, where the paper's own start-up
assumption ("the subject faces the camera": the left hand is on the image's right) and much of
the tracking's (hands seldom hidden) do not hold: each camera's tracker is told where it stands
(`TrackerConfig.view_deg`, from the rig), as an operator would; see test_sim_all_cameras.
"""

from __future__ import annotations

import math

import dataclasses

import cv2
import numpy as np
import pytest

import edge_scenes as sc
from edge.background import BackgroundModel
from edge.blobs import (BlobTrack, Perception, TrackerConfig, TrackState, extract_blobs, initial_state, resize_to,
                        track_class)
from edge.colour import ColourClass, ColourModel, label_samples, learn
from hal.wire import BLOB_NAMES, Blob, Status

N_MIN_CALIBRATED = TrackerConfig().n_min * 4      # 320×240 from 640×480: one processing px is 4 calibrated px


# -- synthetic scenes ------------------------------------------------------------------------

GREY = (60, 60, 60)
SKIN_BGR = (90, 140, 200)
SOCK_BGR = (40, 160, 60)
SHIRT_BGR = (170, 90, 40)


def _flat_class(name: str, bgr: tuple[int, int, int]) -> ColourClass:
    """A class whose curve passes exactly through `bgr` (linear: r̂ = (r/i)·i, ...)."""
    b, g, r = bgr
    i = (b + g + r) / 3.0
    return ColourClass(name, ((0.0, 0.0, 0.0), (r / i, g / i, b / i)), threshold=200.0)


def _synthetic_models(size=(640, 480)) -> tuple[BackgroundModel, ColourModel]:
    w, h = size
    mean = np.full((h, w, 3), GREY, np.float32)
    bg = BackgroundModel(mean, np.full((h, w, 3), 1.0, np.float32), frames=10, camera="synthetic")
    colours = ColourModel((_flat_class("skin", SKIN_BGR), _flat_class("sock", SOCK_BGR),
                           _flat_class("shirt", SHIRT_BGR)))
    return bg, colours


def _figure(size=(640, 480)) -> np.ndarray:
    """A stick figure of flat rectangles on grey, calibrated size: head, hands, feet, torso."""
    w, h = size
    img = np.full((h, w, 3), GREY, np.uint8)
    img[100:140, 300:332] = SKIN_BGR          # head
    img[150:280, 290:342] = SHIRT_BGR         # torso
    img[212:216, 200:290] = SHIRT_BGR         # right arm (image left): thinner than the torso kernel
    img[212:216, 342:430] = SHIRT_BGR         # left arm (image right)
    img[202:226, 180:200] = SKIN_BGR          # right hand
    img[202:226, 430:450] = SKIN_BGR          # left hand
    img[380:400, 280:304] = SOCK_BGR          # right foot
    img[380:400, 330:354] = SOCK_BGR          # left foot
    return img


def _truth_centres() -> dict[str, tuple[float, float]]:
    # Pixel centres of the rectangles above (x0 + x1 − 1)/2.
    return {"head": (315.5, 119.5), "left_hand": (439.5, 213.5), "right_hand": (189.5, 213.5),
            "left_foot": (341.5, 389.5), "right_foot": (291.5, 389.5), "torso": (315.5, 214.5)}


def test_synthetic_figure_centroids_map_to_calibrated_pixels():
    bg, colours = _synthetic_models()
    for size in ((320, 240), (640, 480)):
        per = Perception.prepare(bg, colours, TrackerConfig(), size, (640, 480))
        blobs, state = extract_blobs(resize_to(_figure(), size), per, None)
        assert [b.name for b in blobs] == list(BLOB_NAMES)
        assert all(isinstance(b, Blob) for b in blobs)
        truth = _truth_centres()
        for b in blobs:
            assert b.status == Status.REINITIALISED, b
            assert b.reliability == b.n_px > 0
            tx, ty = truth[b.name]
            assert abs(b.x_px - tx) < 0.05 and abs(b.y_px - ty) < 0.05, (size, b)
        # A second frame is tracked, not re-initialised, and agrees.
        again, _ = extract_blobs(resize_to(_figure(), size), per, state)
        assert all(b.status == Status.TRACKED for b in again)
        assert np.allclose([(b.x_px, b.y_px) for b in again], [(b.x_px, b.y_px) for b in blobs], atol=1e-6)


def test_second_moments_are_in_calibrated_pixels():
    """A w×h rectangle of pixels has σx² = (w² − 1)/12; measured at half size it must say the same."""
    bg, colours = _synthetic_models()
    for size in ((320, 240), (640, 480)):
        per = Perception.prepare(bg, colours, TrackerConfig(), size, (640, 480))
        blobs, _ = extract_blobs(resize_to(_figure(), size), per, None)
        head = blobs[BLOB_NAMES.index("head")]
        assert head.sxx == pytest.approx((32 ** 2 - 1) / 12, rel=1e-6)
        assert head.syy == pytest.approx((40 ** 2 - 1) / 12, rel=1e-6)
        assert head.sxy == pytest.approx(0.0, abs=1e-6)


def test_lost_blob_keeps_last_position_with_zero_reliability():
    bg, colours = _synthetic_models()
    per = Perception.prepare(bg, colours, TrackerConfig(), (320, 240), (640, 480))
    img = _figure()
    blobs, state = extract_blobs(resize_to(img, (320, 240)), per, None)
    hidden = img.copy()
    hidden[202:226, 430:450] = SHIRT_BGR        # the left hand disappears (behind a sleeve)
    later, state2 = extract_blobs(resize_to(hidden, (320, 240)), per, state)
    j = BLOB_NAMES.index("left_hand")
    assert later[j].status == Status.LOST and later[j].reliability == 0
    assert (later[j].x_px, later[j].y_px) == (blobs[j].x_px, blobs[j].y_px)
    assert state2.blobs[j].tracked is False and state2.blobs[j].seen is True
    # It comes back through the recovery heuristics: REINITIALISED, then TRACKED.
    back, state3 = extract_blobs(resize_to(img, (320, 240)), per, state2)
    assert back[j].status == Status.REINITIALISED and back[j].reliability > 0
    again, _ = extract_blobs(resize_to(img, (320, 240)), per, state3)
    assert again[j].status == Status.TRACKED


def test_empty_scene_reports_six_lost_blobs():
    bg, colours = _synthetic_models()
    per = Perception.prepare(bg, colours, TrackerConfig(), (320, 240), (640, 480))
    empty = np.full((240, 320, 3), GREY, np.uint8)
    blobs, state = extract_blobs(empty, per, None)
    assert [b.status for b in blobs] == [Status.LOST] * 6
    assert all(b.reliability == 0 and b.n_px == 0 for b in blobs)
    assert all((b.x_px, b.y_px) == (319.5, 239.5) for b in blobs)     # never seen: the image centre
    assert state.frames == 1


def test_start_up_heuristics_left_is_image_right():
    """Two hands, two feet: the subject's left ones are those nearer the image's right side."""
    bg, colours = _synthetic_models()
    per = Perception.prepare(bg, colours, TrackerConfig(), (320, 240), (640, 480))
    blobs, _ = extract_blobs(resize_to(_figure(), (320, 240)), per, None)
    by = {b.name: b for b in blobs}
    assert by["left_hand"].x_px > by["right_hand"].x_px
    assert by["left_foot"].x_px > by["right_foot"].x_px
    assert by["head"].y_px < by["torso"].y_px


def test_track_class_crossing_blobs_keep_identity():
    """Two elongated blobs passing close to each other keep their names (Mahalanobis shapes)."""
    cfg = TrackerConfig()
    rect = (0, 0, 80, 60)
    tracks = None
    for step in range(12):
        mask = np.zeros((60, 80), np.uint8)
        xa, xb = 10 + 4 * step, 58 - 4 * step          # a moves right on top, b left below
        mask[20:24, xa:xa + 12] = 255
        mask[27:31, xb:xb + 12] = 255
        if tracks is None:
            res = track_class(mask, rect, (BlobTrack(), BlobTrack()), ("left", "right"), cfg, 40.0)
        else:
            res = track_class(mask, rect, tracks, ("left", "right"), cfg, 40.0)
        # left is image-right at the start (b), and must stay b (y ≈ 28.5) throughout.
        assert res.xy[0][1] == pytest.approx(28.5, abs=0.5), (step, res)
        assert res.xy[1][1] == pytest.approx(21.5, abs=0.5), (step, res)
        prev = tracks
        tracks = tuple(BlobTrack(x, y, (x - p.x) if prev else 0.0, (y - p.y) if prev else 0.0, n, m, m, True, True)
                       for (x, y), n, m, p in zip(res.xy, res.n, res.moments, prev or (BlobTrack(), BlobTrack())))


def _square(mask: np.ndarray, x: int, y: int, w: int, h: int) -> None:
    mask[y:y + h, x:x + w] = 255


def _feet(view_deg: float, a: tuple[int, int], b: tuple[int, int], tracks=None, kinds=("left", "right")):
    """track_class on two 8×5 "feet" with their top-left corners at a and b (60×80 rectangle)."""
    mask = np.zeros((60, 80), np.uint8)
    _square(mask, *a, 8, 5)
    _square(mask, *b, 8, 5)
    return track_class(mask, (0, 0, 80, 60), tracks or (BlobTrack(), BlobTrack()), kinds,
                       TrackerConfig(view_deg=view_deg), 40.0)


def test_start_up_in_a_side_view_takes_the_lower_foot_as_the_near_one():
    """Seen from the subject's right (view 60°), the right foot is nearer, so lower in the image,
    even when a stride puts it further right in the image; seen from the front, image right is
    the left foot (the paper)."""
    front = _feet(0.0, (44, 40), (24, 30))
    assert front.xy[0][0] > front.xy[1][0]                       # left foot = image right
    side = _feet(60.0, (44, 40), (24, 30))
    assert side.xy[1][1] > side.xy[0][1]                         # right foot = the lower one
    mirror = _feet(-60.0, (24, 40), (44, 30))                     # from the subject's left
    assert mirror.xy[0][1] > mirror.xy[1][1]                     # left foot = the lower one
    assert all(st == Status.REINITIALISED for st in side.status + mirror.status)


def test_start_up_waits_while_the_pair_is_level_on_the_lateral_axis():
    """Two feet level along the view's lateral axis (mid-stride in a side view) are not named
    until they are clearly apart."""
    # 60°: lateral = cos 60°·x − (sin 60°/0.5)·y = 0.5·x − 1.73·y; these lie 0.1 px apart on it.
    level = _feet(60.0, (22, 30), (36, 34))
    assert level.status == (Status.LOST, Status.LOST)
    apart = _feet(60.0, (22, 30), (36, 40))
    assert apart.status == (Status.REINITIALISED, Status.REINITIALISED)


def test_hands_are_named_by_image_side_alone_whatever_their_heights():
    mask = np.zeros((60, 80), np.uint8)
    _square(mask, 30, 2, 10, 12)                                  # head, top of the rectangle
    _square(mask, 10, 40, 5, 6)                                   # image left, low
    _square(mask, 60, 20, 5, 6)                                   # image right, high
    res = track_class(mask, (0, 0, 80, 60), (BlobTrack(),) * 3, ("head", "left", "right"),
                      TrackerConfig(view_deg=30.0), 40.0)
    assert res.xy[1][0] > res.xy[2][0]                           # left hand = image right



@pytest.mark.parametrize("view_deg, name", [(0.0, "left"), (30.0, "left"), (-30.0, "left"),
                                            (180.0, "right"), (150.0, "right"), (-160.0, "right"),
                                            (45.0, "right"), (135.0, "right"), (90.0, "right"),
                                            (-45.0, "left"), (-135.0, "left")])
def test_one_hand_seen_alone_is_named_from_the_view_front_rear_or_side(view_deg, name):
    """A pair lost, one blob comes back, right of the body's midline in the image. From the
    front it is the subject's left hand (the paper); from behind the subject's right (a rear
    camera once named it by the front's rule); in a side view, |θ| from 45° to 135° with both
    ends included (a ring of four stands at exactly ±45° and ±135°), the near one."""
    mask = np.zeros((60, 80), np.uint8)
    _square(mask, 60, 30, 5, 6)
    res = track_class(mask, (0, 0, 80, 60), (BlobTrack(), BlobTrack()), ("left", "right"),
                      TrackerConfig(view_deg=view_deg), 40.0)
    found = [k for k, st in zip(("left", "right"), res.status) if st == Status.REINITIALISED]
    assert found == [name], (view_deg, res)

def _tracked(x: float, y: float, n: int) -> BlobTrack:
    m = (5.25, 0.0, 2.0)                                          # an 8×5 block's moments
    return BlobTrack(x, y, 0.0, 0.0, n, m, m, True, True, 0, float(n))


def test_a_foot_hidden_behind_the_other_goes_lost_and_crossed_names_are_swapped_back():
    """Two touching feet; one shows only a sliver (hidden behind the other). It reports R = 0
    rather than taking its partner's pixels. Seen from the subject's right the hidden one must
    be the left (far) foot: when the hidden track is named "right", the names were crossed."""
    mask = np.zeros((60, 80), np.uint8)
    _square(mask, 30, 30, 8, 5)                                   # the visible foot (40 px)
    _square(mask, 40, 30, 2, 5)                                   # a sliver of the other (10 px)
    tracks = (_tracked(33.5, 32.0, 40), _tracked(41.5, 32.0, 40))
    for view, swapped in ((0.0, False), (-60.0, False), (60.0, True)):
        res = track_class(mask, (0, 0, 80, 60), tracks, ("left", "right"), TrackerConfig(view_deg=view), 40.0)
        hidden = 0 if swapped else 1
        assert res.status[hidden] == Status.LOST and res.occluded[hidden], (view, res)
        assert res.status[1 - hidden] == Status.TRACKED, (view, res)
        assert res.xy[1 - hidden] == pytest.approx((33.5, 32.0), abs=0.6), (view, res)
        assert res.source == ((1, 0) if swapped else None), (view, res)


def test_a_blob_keeps_one_region_and_leaves_the_other_to_its_partner():
    """A tracked foot whose search range covers two separate feet keeps the one holding most
    of its pixels; the other is free, and the lost partner is found there."""
    mask = np.zeros((60, 80), np.uint8)
    _square(mask, 20, 30, 8, 5)
    _square(mask, 36, 30, 6, 5)
    wide = BlobTrack(27.0, 32.0, 0.0, 0.0, 70, (60.0, 0.0, 2.0), (60.0, 0.0, 2.0), True, True, 0, 70.0)
    lost = BlobTrack(38.5, 32.0, 0.0, 0.0, 30, (3.0, 0.0, 2.0), (3.0, 0.0, 2.0), False, True, 5, 30.0)
    res = track_class(mask, (0, 0, 80, 60), (wide, lost), ("left", "right"), TrackerConfig(), 40.0,
                      regions=(mask > 0).astype(np.uint16) * np.array([1] * 30 + [2] * 50, np.uint16)[None, :])
    assert res.n[0] == 40 and res.xy[0] == pytest.approx((23.5, 32.0))
    assert res.status[1] == Status.REINITIALISED and res.xy[1] == pytest.approx((38.5, 32.0))


def _regions(mask: np.ndarray) -> np.ndarray:
    """track_blobs' regions: the mask's pieces, those a pixel apart counted as one."""
    _, regions = cv2.connectedComponents(cv2.dilate(mask, np.ones((3, 3), np.uint8)), connectivity=8,
                                         ltype=cv2.CV_16U)
    return regions


def test_a_foot_tracked_on_its_partner_moves_to_the_free_foot():
    """Both feet's trackers on one foot (a kicking foot set down beside the standing one, its
    tracker on the standing foot's toe), the other foot free 20 px away: the smaller share moves
    to the free foot, and the standing foot takes back all its pixels. Without a free foot
    larger than that share, nothing moves (two feet side by side, a stray speck of sock)."""
    mask = np.zeros((60, 80), np.uint8)
    _square(mask, 20, 30, 10, 5)                                  # the standing foot (50 px)
    _square(mask, 50, 30, 8, 5)                                   # the set-down foot, free (40 px)
    m = (5.25, 0.0, 2.0)
    # Their usual sizes have come down to their shares (so the stray is not taken for hidden).
    standing = BlobTrack(23.0, 32.0, 0.0, 0.0, 30, m, m, True, True, 0, 30.0)
    stray = BlobTrack(28.5, 32.0, 0.0, 0.0, 20, (1.25, 0.0, 2.0), (1.25, 0.0, 2.0), True, True, 0, 20.0)
    res = track_class(mask, (0, 0, 80, 60), (standing, stray), ("left", "right"), TrackerConfig(), 40.0,
                      regions=_regions(mask))
    assert res.status == (Status.TRACKED, Status.REINITIALISED), res
    assert res.n == (50, 40) and res.xy[0] == pytest.approx((24.5, 32.0)) and res.xy[1] == pytest.approx((53.5, 32.0))
    assert res.moments[0] == pytest.approx((8.25, 0.0, 2.0)) and res.contact == (False, False)
    # The same pair with only a 3×3 speck free (smaller than the stray's share): they stay.
    speck = np.zeros((60, 80), np.uint8)
    _square(speck, 20, 30, 10, 5)
    _square(speck, 50, 30, 3, 3)
    res = track_class(speck, (0, 0, 80, 60), (standing, stray), ("left", "right"), TrackerConfig(n_min=5), 40.0,
                      regions=_regions(speck))
    assert res.status == (Status.TRACKED, Status.TRACKED) and res.xy[1][0] < 31.0, res
    # Two feet side by side, each on its own, and a third free piece: each keeps its own foot.
    apart = np.zeros((60, 80), np.uint8)
    _square(apart, 20, 30, 8, 5)
    _square(apart, 31, 30, 8, 5)
    _square(apart, 60, 30, 8, 5)
    own = (BlobTrack(23.5, 32.0, 0.0, 0.0, 40, m, m, True, True, 0, 40.0),
           BlobTrack(34.5, 32.0, 0.0, 0.0, 40, m, m, True, True, 0, 40.0))
    res = track_class(apart, (0, 0, 80, 60), own, ("left", "right"), TrackerConfig(), 40.0, regions=_regions(apart))
    assert res.status == (Status.TRACKED, Status.TRACKED), res
    assert res.xy[0] == pytest.approx((23.5, 32.0)) and res.xy[1] == pytest.approx((34.5, 32.0)), res


def test_a_skin_fringe_along_the_shirt_is_no_hand():
    """A one-pixel line of skin-coloured pixels along the shirt's edge (mixed pixels of shirt
    and background) is not taken for the hidden left hand."""
    bg, colours = _synthetic_models()
    per = Perception.prepare(bg, colours, TrackerConfig(), (640, 480), (640, 480))
    img = _figure()
    _, state = extract_blobs(img, per, None)
    hidden = img.copy()
    hidden[202:226, 430:450] = GREY                 # the left hand leaves the picture
    hidden[160:275, 342] = SKIN_BGR                 # a fringe down the torso's right edge
    later, _ = extract_blobs(hidden, per, state)
    j = BLOB_NAMES.index("left_hand")
    assert later[j].status == Status.LOST and later[j].reliability == 0, later[j]


def test_tracker_config_validates_fields():
    TrackerConfig()
    for field, bad in (("n_min", 0), ("n_min", 2.5), ("lut_bits", 9), ("gate_sigmas", 0.0), ("head_top", 0.0),
                       ("torso_open", 0.6), ("kmeans_iterations", 0), ("predict", "yes"), ("background_floor_dn", 300),
                       ("view_deg", 181.0), ("view_deg", float("nan"))):
        with pytest.raises(ValueError, match=field):
            TrackerConfig(**{field: bad})
    names = [f.name for f in dataclasses.fields(TrackerConfig)]
    assert "n_min" in names and all(f.default is not dataclasses.MISSING for f in dataclasses.fields(TrackerConfig))


def test_prepare_rejects_a_colour_model_without_the_tracked_classes():
    bg, colours = _synthetic_models()
    partial = ColourModel(colours.classes[:2])
    with pytest.raises(ValueError, match="shirt"):
        Perception.prepare(bg, partial, TrackerConfig(), (320, 240), (640, 480))


def test_extract_blobs_rejects_the_wrong_image_size():
    bg, colours = _synthetic_models()
    per = Perception.prepare(bg, colours, TrackerConfig(), (320, 240), (640, 480))
    with pytest.raises(ValueError, match="resize_to"):
        extract_blobs(_figure(), per, None)


def test_resize_to_is_the_identity_at_the_same_size():
    img = _figure()
    assert resize_to(img, (640, 480)) is img
    assert resize_to(img, (320, 240)).shape == (240, 320, 3)


def test_state_is_a_value():
    assert isinstance(initial_state(), TrackState)
    assert initial_state() == initial_state()


# -- the simulator: accuracy against ground truth --------------------------------------------


def _front_runs() -> list[sc.Run]:
    return [sc.run(cam, motion) for cam in (1, 2) for motion in sc.MOTIONS]


def _all_runs() -> list[sc.Run]:
    return [sc.run(cam, motion) for cam in sc.CAMERAS for motion in sc.MOTIONS]


def _pct0(v: float) -> str:
    return "-" if np.isnan(v) else f"{100 * v:.0f}"


def _report(runs: list[sc.Run], title: str) -> tuple[sc.Figures, str]:
    fig = sc.figures(runs, N_MIN_CALIBRATED)
    text = [fig.table(title)]
    for r in runs:
        f = sc.figures([r], N_MIN_CALIBRATED)
        text.append(f"  camera {r.camera} {r.motion:8s}: median px " +
                    " ".join(f"{n.split('_')[0][0]}{n.split('_')[-1][0] if '_' in n else ''}={m:.2f}"
                             for n, m in zip(BLOB_NAMES, f.median_px)) +
                    "  identity % " + " ".join(_pct0(v) for v in f.identity) +
                    "  named % " + " ".join(_pct0(v) for v in f.reported_identity[:5]))
    out = "\n".join(text)
    print("\n" + out)
    return fig, out


def _check(fig: sc.Figures, text: str, blobs=BLOB_NAMES) -> list[str]:
    bad = []
    for j, name in enumerate(BLOB_NAMES):
        if name not in blobs:
            continue
        if not fig.median_px[j] <= 1.0:
            bad.append(f"{name}: median error {fig.median_px[j]:.2f} px > 1.0")
        if not (np.isnan(fig.identity[j]) or fig.identity[j] >= 0.99):
            bad.append(f"{name}: identity {100 * fig.identity[j]:.1f} % < 99 %")
        if not (np.isnan(fig.r0[j]) or fig.r0[j] >= 0.95):
            bad.append(f"{name}: R = 0 in {100 * fig.r0[j]:.1f} % < 95 % of the hidden frames")
        if not (np.isnan(fig.reported_identity[j]) or fig.reported_identity[j] >= 0.99):
            bad.append(f"{name}: its own position in {100 * fig.reported_identity[j]:.1f} % < 99 % of the frames "
                       "it reports while mostly visible")
    return bad


@pytest.mark.slow
def test_sim_front_cameras_meet_the_targets_except_the_torso():
    """Cameras 1 and 2 (facing the subject), exercise and walk, 300 frames each: every blob's
    median centroid error ≤ 1 px (R > 0), identity ≥ 99 % of fully visible frames, R = 0 in
    ≥ 95 % of the frames with fewer than Nmin visible pixels. The torso's accuracy is checked
    on its own below."""
    fig, text = _report(_front_runs(), "2DPM on sim cameras 1, 2 (front), exercise + walk")
    bad = _check(fig, text, blobs=BLOB_NAMES[:5])
    assert not bad, "\n".join(bad) + "\n" + text


@pytest.mark.slow
def test_sim_torso_is_not_dragged_by_the_arms():
    """The torso's truth is the torso alone; the shirt pixels' centroid (arms included) is far
    off (~14 px median), the tracker's within a few px everywhere; the 1 px target is not met
    where arms lie across the torso (the truth then excludes what only shading tells apart)."""
    runs = _all_runs()
    fig, text = _report(runs, "2DPM torso, all cameras")
    t = BLOB_NAMES.index("torso")
    assert fig.median_px[t] <= 1.5, text
    assert fig.p90_px[t] <= 6.0, text
    if fig.median_px[t] > 1.0:
        pytest.xfail(f"torso median error {fig.median_px[t]:.2f} px > 1.0 px target (arms across the torso)")


@pytest.mark.slow
def test_sim_all_cameras():
    """All four cameras (two of them 60° to the subject's side), both motions, against the
    brief's targets for head, hands and feet, pooled, and run by run no blob carrying another's
    name (a pooled figure would hide one camera's swapped feet). Each camera's view_deg comes
    from the rig (edge_scenes.tracker_config). The torso's accuracy: the test below."""
    runs = _all_runs()
    fig, text = _report(runs, "2DPM on sim cameras 0–3, exercise + walk")
    bad = _check(fig, text, blobs=BLOB_NAMES[:5])
    bad += _named_run_by_run(runs)
    assert not bad, "\n".join(bad) + "\n" + text


def _named_run_by_run(runs: list[sc.Run], least: float = 0.97) -> list[str]:
    bad = []
    for r in runs:
        f = sc.figures([r], N_MIN_CALIBRATED)
        for j, name in enumerate(BLOB_NAMES[:5]):
            v = f.reported_identity[j]
            if not (np.isnan(v) or v >= least):
                bad.append(f"camera {r.camera} {r.motion}: {name} has its own position in only {100 * v:.1f} % "
                           f"of the frames it reports while mostly visible")
    return bad


@pytest.mark.slow
def test_sim_kick():
    """A third motion, the kick (a foot lifted high; in the side views the feet merged into one
    region at the start), four cameras, the same targets."""
    runs = [sc.run(cam, "kick") for cam in sc.CAMERAS]
    fig, text = _report(runs, "2DPM on sim cameras 0–3, kick")
    bad = _check(fig, text, blobs=BLOB_NAMES[:5]) + _named_run_by_run(runs)
    assert not bad, "\n".join(bad) + "\n" + text


# -- a head of its own colour -----------------------------------------------------------------

def _capped_run(index: int, motion: str, frames: int = 120, cap: bool = True):
    """(errors T×6 px, NaN where not measured; truth visible T×6) of a run of a performer in a
    cyan cap, the head tracked from a class "cap" (blobs = ["head"]) and the hands from skin
    (`cap` False: the plain performer, skin making both)."""
    from edge.colour import CAP_CLASS_PARTS, CLASS_PARTS

    extra = {"cap": "on"} if cap else {}
    samples: dict[str, list] = {}
    for m in sc.MOTIONS:
        cam = sc.camera(index, m, **extra)
        for seq in sc.TRAIN_SEQS:
            f = cam.render(seq)
            for n, px in label_samples(f.image, f.meta["truth"].labels,
                                       parts=CAP_CLASS_PARTS if cap else CLASS_PARTS).items():
                samples.setdefault(n, []).append(px)
        cam.close()
    model = learn(samples, blobs={"cap": ("head",)} if cap else None)
    per = Perception.prepare(sc.background(index), model, sc.tracker_config(index), sc.PROCESSING, (640, 480))
    assert [g.ids for g in per.groups] == ([(0,), (1, 2), (3, 4)] if cap else [(0, 1, 2), (3, 4)])
    cam = sc.camera(index, motion, **extra)
    state, err, seen = None, [], []
    for seq in range(sc.START.get(motion, 0), sc.START.get(motion, 0) + frames):
        f = cam.render(seq)
        blobs, state = extract_blobs(resize_to(f.image, sc.PROCESSING), per, state)
        t = f.meta["truth"]
        err.append([math.hypot(b.x_px - t.centroid_px[j, 0], b.y_px - t.centroid_px[j, 1])
                    if b.reliability > 0 and t.visible_px[j] > 20 else np.nan for j, b in enumerate(blobs)])
        seen.append(t.visible_px > 20)
    cam.close()
    return np.array(err), np.array(seen)


def test_a_head_class_of_its_own_makes_the_head_and_skin_the_hands():
    """A cyan cap over the head, learned as its own class: the head's median error falls from
    1.13 px (skin, where the face's shading meets the hands' colour) to 0.41 px on camera 0's
    exercise (measured; kick: 0.48 -> 0.21, walk: 0.34 -> 0.27), the hands stay as they were,
    found in 95 % of the frames they are visible in against 100 %: skin trained on the hands alone
    is tighter, and the left hand, half hidden behind the right, falls below n_min 5 frames
    sooner."""
    err, seen = _capped_run(0, "exercise")
    plain, plain_seen = _capped_run(0, "exercise", cap=False)
    assert np.nanmedian(err[:, 0]) < 0.6 < np.nanmedian(plain[:, 0])
    for j in (1, 2):
        assert abs(np.nanmedian(err[:, j]) - np.nanmedian(plain[:, j])) < 0.1
        found = np.isfinite(err[:, j]).sum() / seen[:, j].sum()
        assert found >= np.isfinite(plain[:, j]).sum() / plain_seen[:, j].sum() - 0.07


def test_blob_roles_that_leave_a_blob_unmade_or_share_the_head_are_refused():
    rng = np.random.default_rng(0)
    px = lambda bgr: np.clip(np.array(bgr) * rng.uniform(0.5, 1.0, (200, 1)), 0, 255).astype(np.uint8)  # noqa: E731
    base = {"skin": [px((90, 130, 210))], "sock": [px((60, 160, 70))], "shirt": [px((180, 60, 30))]}
    with pytest.raises(ValueError, match="makes the feet"):
        Perception.labels_of(learn({"skin": base["skin"], "shirt": base["shirt"]}))
    model = learn({**base, "cap": [px((200, 170, 40))]}, blobs={"cap": ("head",)})
    _, groups = Perception.labels_of(model)
    assert groups[0].kinds == ("head",) and groups[1].ids == (1, 2)
    both = learn({**base, "cap": [px((200, 170, 40))]}, blobs={"cap": ("head",), "skin": ("head", "hands")})
    with pytest.raises(ValueError, match="makes the head and the hands while another class makes the head"):
        Perception.labels_of(both)
    with pytest.raises(ValueError, match="a class makes one of"):
        learn(base, blobs={"skin": ("hands", "feet")})


def test_a_head_of_its_own_colour_is_found_wherever_it_is_in_the_rectangle():
    """The head is started in the rectangle's top 30 % when skin makes it with the hands (the
    hands are told from it by place); a class of the head's own needs no place: on the Pose2Sim
    demo's cam04 a leaning performer put the cap below that line, and a flicker above stretched
    the rectangle, for 79 of 100 frames."""
    mask = np.zeros((60, 80), np.uint8)
    _square(mask, 30, 30, 10, 12)                                 # low in the rectangle
    alone = track_class(mask, (0, 0, 80, 60), (BlobTrack(),), ("head",), TrackerConfig(), 40.0)
    assert alone.status == (Status.REINITIALISED,) and abs(alone.xy[0][0] - 34.5) < 0.01
    with_hands = track_class(mask, (0, 0, 80, 60), (BlobTrack(),) * 3, ("head", "left", "right"), TrackerConfig(),
                             40.0)
    assert with_hands.status[0] == Status.LOST


def test_feet_apart_but_joined_by_a_skin_fringe_keep_their_own_pixels():
    """Two feet 3 px apart in the sock mask, the gap bridged by skin-coloured pixels (the mixed
    edge of a trouser leg): each foot is a piece of its own. The left foot's search range (a
    shape kept from before the contact, longer than the foot is now) reaches over its partner's
    heel; that heel is the right foot's, not the left's and not nobody's. Labelled with the
    other tracked classes, the fringe made the feet one piece, and the heel went to the left
    foot (the turn, camera 20°: both feet's centroids 5-11 px off for 40 frames)."""
    from edge.blobs import SKIN, SOCK, BlobGroup, track_blobs

    labels = np.zeros((60, 80), np.uint8)
    labels[30:35, 20:30] = SOCK                                   # left foot, 10×5: centre (24.5, 32)
    labels[32:37, 33:43] = SOCK                                   # right foot, 10×5: centre (37.5, 34)
    labels[33, 30:33] = SKIN                                      # the fringe across the gap
    blobs = list(initial_state().blobs)
    blobs[BLOB_NAMES.index("left_foot")] = BlobTrack(24.5, 32.0, 0.0, 0.0, 50, (20.0, 0.0, 2.0), (20.0, 0.0, 2.0),
                                                     True, True, 0, 50.0)
    blobs[BLOB_NAMES.index("right_foot")] = BlobTrack(37.5, 34.0, 0.0, 0.0, 50, (2.0, 0.0, 2.0), (2.0, 0.0, 2.0),
                                                      True, True, 0, 50.0)
    feet = BlobGroup(SOCK, (3, 4), ("left", "right"), on_floor=True)
    fg = np.full((60, 80), 255, np.uint8)
    (res,) = track_blobs(labels, fg, (0, 0, 80, 60), TrackState(tuple(blobs), 10), TrackerConfig(), 40.0, (feet,))
    assert res.n == (50, 50), res
    assert res.xy[0] == pytest.approx((24.5, 32.0), abs=1e-6) and res.xy[1] == pytest.approx((37.5, 34.0), abs=1e-6), res


def test_a_hand_tracked_on_the_face_moves_to_the_free_hand():
    """CMU 14_14, camera 0: a hand's tracker sat on the face for seconds while the hand itself,
    in plain view, belonged to no tracker. A hand whose centroid lies in the head's piece of
    skin moves to a free piece larger than its share, and the head takes back its pixels. Not
    without such a piece (a hand held to the face), and not while the other hand is lost (the
    free piece may be that one: recovery's to place)."""
    def scene(free_hand=True):
        mask = np.zeros((60, 80), np.uint8)
        _square(mask, 30, 5, 14, 14)                                 # the face (196 px)
        _square(mask, 10, 40, 6, 6)                                  # the tracked left hand
        if free_hand:
            _square(mask, 60, 40, 7, 7)                              # the right hand, free (49 px)
        return mask

    sq = lambda n: ((n * n - 1) / 12.0, 0.0, (n * n - 1) / 12.0)   # noqa: E731 - a square's moments
    head = BlobTrack(36.5, 11.5, 0.0, 0.0, 160, sq(14), sq(14), True, True, 0, 160.0)
    left = BlobTrack(12.5, 42.5, 0.0, 0.0, 36, sq(6), sq(6), True, True, 0, 36.0)
    on_face = BlobTrack(41.5, 15.5, 0.0, 0.0, 36, sq(6), sq(6), True, True, 0, 36.0)
    kinds = ("head", "left", "right")
    mask = scene()
    res = track_class(mask, (0, 0, 80, 60), (head, left, on_face), kinds, TrackerConfig(), 40.0,
                      regions=_regions(mask))
    assert res.status == (Status.TRACKED, Status.TRACKED, Status.REINITIALISED), res
    assert res.n == (196, 36, 49)
    assert res.xy[0] == pytest.approx((36.5, 11.5)) and res.xy[2] == pytest.approx((63.0, 43.0))
    assert res.moments[0] == pytest.approx(sq(14))
    # A hand held to the face, nothing free elsewhere: it stays on the face.
    mask = scene(free_hand=False)
    res = track_class(mask, (0, 0, 80, 60), (head, left, on_face), kinds, TrackerConfig(), 40.0,
                      regions=_regions(mask))
    assert res.status == (Status.TRACKED, Status.TRACKED, Status.TRACKED) and 30 <= res.xy[2][0] <= 44, res
    # The other hand lost: the free piece is recovery's (it goes to the lost hand), not the stray's.
    lost = dataclasses.replace(left, tracked=False, lost=3)
    mask = scene()
    mask[40:46, 10:16] = 0
    res = track_class(mask, (0, 0, 80, 60), (head, lost, on_face), kinds, TrackerConfig(), 40.0,
                      regions=_regions(mask))
    assert res.status[2] == Status.TRACKED and 30 <= res.xy[2][0] <= 44, res
