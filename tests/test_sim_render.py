# SPDX-License-Identifier: MIT
"""The renderer's ground truth: centroids, pixel counts, occlusion and depth order, colour."""

from __future__ import annotations

import numpy as np
import pytest

from hal.sim.performer import CLOTH_NAMES, PART_CLOTH
from hal.sim.render import pixel_rays
from hal.sim.truth import BLOB_NAMES, PART_NAMES, centroids_from_labels
from hal.sim.world import SimConfig, World

HEAD, LEFT_HAND, TORSO = (BLOB_NAMES.index(b) for b in ("head", "left_hand", "torso"))
TORSO_LABEL = PART_NAMES.index("torso") + 1
LEFT_HAND_LABEL = PART_NAMES.index("left_hand") + 1


@pytest.fixture(scope="module")
def exercise():
    world = World(SimConfig(motion="exercise", noise_dn=0.0))
    return world, [world.renderer(i) for i in range(len(world.rig))]


def _frames(world, renderers, times):
    for t in times:
        solids = world.solids(t)
        for r in renderers:
            image, truth = r.render(solids, t, int(round(t * 30)))
            yield t, r, solids, image, truth


def test_fully_visible_head_projects_onto_its_centroid(exercise):
    world, renderers = exercise
    checked = 0
    for t, r, solids, image, truth in _frames(world, renderers, np.arange(0.0, 4.0, 0.5)):
        assert truth.fully_visible[HEAD], f"head hidden at t={t} in camera {r.index}"
        px = r.camera.project(truth.blob_centres_m[HEAD:HEAD + 1])[0]
        assert np.linalg.norm(px - truth.centroid_px[HEAD]) < 1.0
        checked += 1
    assert checked == 8 * len(renderers)


def test_fully_visible_blobs_project_onto_their_centroids_in_every_motion():
    for motion in ("kick", "walk", "idle"):
        world = World(SimConfig(motion=motion, noise_dn=0.0))
        renderers = [world.renderer(i) for i in (0, 3)]
        seen = 0
        for t, r, solids, image, truth in _frames(world, renderers, np.arange(0.1, 2.5, 0.6)):
            for b in np.flatnonzero(truth.fully_visible):
                px = r.camera.project(truth.blob_centres_m[b:b + 1])[0]
                assert np.linalg.norm(px - truth.centroid_px[b]) < 1.0, (motion, t, BLOB_NAMES[b])
                seen += 1
        assert seen >= 12


def test_counts_and_centroids_agree_with_the_label_image(exercise):
    world, renderers = exercise
    for t, r, solids, image, truth in _frames(world, renderers, (0.3, 2.9)):
        assert np.all(truth.visible_px <= truth.own_px)
        assert np.all(truth.own_px > 0)
        n, c = centroids_from_labels(truth.labels)
        np.testing.assert_array_equal(n, truth.visible_px)
        np.testing.assert_allclose(c, truth.centroid_px, atol=1e-9)


@pytest.mark.parametrize("t, side, cams", [(3.0, "left", (0, 1)), (1.0, "right", (2, 3))])
def test_a_hand_crossing_the_chest_hides_the_torso(exercise, t, side, cams):
    """Stretched to one side, the other arm crosses the chest: the cameras on that side see the
    hand and forearm in front of the torso (paper 5.2's occlusions)."""
    world, renderers = exercise
    solids = world.solids(t)
    hand, fore = PART_NAMES.index(f"{side}_hand"), PART_NAMES.index(f"{side}_forearm")
    for cam in cams:
        r = renderers[cam]
        _, truth = r.render(solids, t, int(t * 30))
        assert truth.visible_px[TORSO] < truth.own_px[TORSO]
        # Where that hand or forearm is seen, the torso's solid lies behind it, further away.
        ys, xs = np.nonzero(np.isin(truth.labels, [hand + 1, fore + 1]))
        rays = pixel_rays(r.camera)[ys, xs]
        t_torso = _ray_solid(r.centre, rays, solids, TORSO_LABEL - 1)
        behind = np.isfinite(t_torso)
        assert behind.sum() > 50, cam
        t_arm = np.minimum(_ray_solid(r.centre, rays[behind], solids, hand),
                           _ray_solid(r.centre, rays[behind], solids, fore))
        assert np.all(t_arm < t_torso[behind])


def _ray_solid(o: np.ndarray, d: np.ndarray, solids, k: int) -> np.ndarray:
    """Reference float64 intersection (nearest positive t, inf for a miss) of rays with part k:
    the cylinder and both end caps tested separately, no shortcuts."""
    A = solids.frame[k].T / solids.radii_m[k][:, None]
    ol = A @ (o - solids.centre_m[k])
    dl = d @ A.T
    hz = solids.half_m[k] / solids.radii_m[k][2]
    best = np.full(len(d), np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        if hz > 0:
            a = dl[:, 0] ** 2 + dl[:, 1] ** 2
            b = ol[0] * dl[:, 0] + ol[1] * dl[:, 1]
            c = ol[0] ** 2 + ol[1] ** 2 - 1
            disc = b * b - a * c
            for sign in (-1, 1):
                t = (-b + sign * np.sqrt(disc)) / a
                z = ol[2] + t * dl[:, 2]
                ok = (disc >= 0) & (np.abs(z) <= hz) & (t > 0)
                best = np.where(ok & (t < best), t, best)
        for cz in ((-hz, hz) if hz > 0 else (0.0,)):
            oc = ol - np.array([0, 0, cz])
            a2 = (dl ** 2).sum(1)
            b2 = dl @ oc
            c2 = oc @ oc - 1
            disc2 = b2 * b2 - a2 * c2
            for sign in (-1, 1):
                t = (-b2 + sign * np.sqrt(disc2)) / a2
                ok = (disc2 >= 0) & (t > 0)
                best = np.where(ok & (t < best), t, best)
    return best


@pytest.mark.parametrize("motion, t", [("exercise", 3.0), ("kick", 1.0), ("walk", 0.4)])
def test_labels_match_a_float64_reference_ray_caster(motion, t):
    """Every pixel's label is the nearest solid along its ray (per-pixel z-buffer, not painter's)."""
    world = World(SimConfig(motion=motion, noise_dn=0.0))
    r = world.renderer(2)
    solids = world.solids(t)
    _, truth = r.render(solids, t, 0)
    ys, xs = np.nonzero(truth.labels)
    y0, y1, x0, x1 = ys.min() - 3, ys.max() + 4, xs.min() - 3, xs.max() + 4
    rays = pixel_rays(r.camera)[y0:y1, x0:x1].reshape(-1, 3)
    ts = np.stack([_ray_solid(r.centre, rays, solids, k) for k in range(len(PART_NAMES))], axis=1)
    nearest = np.argmin(ts, axis=1) + 1
    ref = np.where(np.isfinite(ts.min(axis=1)), nearest, 0).reshape(y1 - y0, x1 - x0)
    got = truth.labels[y0:y1, x0:x1]
    wrong = ref != got
    # Disagreements are allowed only on silhouettes and seams, where float32 and float64 can
    # differ about a grazing ray or two surfaces within a hair of each other.
    srt = np.sort(ts, axis=1)
    with np.errstate(invalid="ignore"):
        tie = ((srt[:, 1] - srt[:, 0]) < 1e-3).reshape(ref.shape)
    edge = np.zeros_like(wrong)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            edge |= np.roll(np.roll(ref, dy, 0), dx, 1) != ref
    assert not (wrong & ~edge & ~tie).any()
    assert wrong.sum() <= 0.002 * (ref > 0).sum() + 3
    assert (ref > 0).sum() > 5000


def test_every_clothing_colour_spans_a_range_of_brightness(exercise):
    """Lit by a warm key, a cool fill and ambient, each colour is a curve in RGB, not a point."""
    world, renderers = exercise
    _, r, _, image, truth = next(_frames(world, renderers[1:2], (0.5,)))
    px = image.astype(np.float64)
    for cloth, name in enumerate(CLOTH_NAMES):
        labels = [k + 1 for k, c in enumerate(PART_CLOTH) if c == cloth]
        inner = np.isin(truth.labels, labels)
        # Away from the edges, where the lens blur mixes in the background.
        import cv2
        inner = cv2.erode(inner.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        rgb = px[inner]
        i = rgb.mean(axis=1)
        lo, hi = np.percentile(i, [5, 95])
        assert hi - lo > (40 if name in ("shirt", "skin") else 25), name
        # Chromaticity changes with the light mix: brighter pixels are warmer (the key is warm).
        chroma = rgb / rgb.sum(axis=1, keepdims=True)
        bright = i > np.percentile(i, 75)
        dark = i < np.percentile(i, 25)
        assert chroma[bright, 2].mean() > chroma[dark, 2].mean(), name   # red share (BGR)


def test_colours_are_the_papers_classes(exercise):
    world, renderers = exercise
    _, r, _, image, truth = next(_frames(world, renderers[1:2], (0.5,)))
    mean = {}
    for cloth, name in enumerate(CLOTH_NAMES):
        m = np.isin(truth.labels, [k + 1 for k, c in enumerate(PART_CLOTH) if c == cloth])
        mean[name] = image[m].mean(axis=0)   # BGR
    assert mean["skin"][2] > mean["skin"][1] > mean["skin"][0]
    assert mean["shirt"][0] > mean["shirt"][1] > mean["shirt"][2]
    assert mean["socks"][1] > mean["socks"][0] and mean["socks"][1] > mean["socks"][2]
    # plum trousers: red and blue well above green, unlike skin (red > green > blue)
    assert mean["trousers"][2] > mean["trousers"][1] + 10 and mean["trousers"][0] > mean["trousers"][1] + 10


def test_the_collar_reaches_the_chin(exercise):
    """The shirt's high collar meets the chin: no skin-coloured neck extends the head blob down.
    (Head and collar are rounded and touch under the chin; beside it, and seen from the side, the
    jaw shows the background under it, as a real one does.)"""
    world, renderers = exercise
    for t, r, solids, image, truth in _frames(world, renderers[1:3], (0.0, 1.0, 3.0)):   # front cameras
        head = truth.labels == PART_NAMES.index("head") + 1
        c = int(np.median(np.nonzero(head)[1]))
        chin = np.nonzero(head[:, c])[0].max()
        assert (truth.labels[chin + 1:chin + 3, c] == TORSO_LABEL).any(), (t, r.index)


def test_the_simulated_cameras_renderer_is_camera_renderer(exercise):
    """Issue 13: `host.space.render.Renderer` (the avatar view) is the only class named Renderer;
    the simulator's per-camera one is `CameraRenderer`."""
    import hal.sim.render as render

    world, renderers = exercise
    assert all(isinstance(r, render.CameraRenderer) for r in renderers)
    assert not hasattr(render, "Renderer")
