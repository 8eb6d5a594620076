# SPDX-License-Identifier: MIT
"""Camera model and rig files: projection, rays, undistortion, and lossless round trips of real rigs."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from hal.calibration import CameraModel, Rig, arc_rig
from hal.errors import ConfigError

REAL_RIGS = [
    "pose2sim-demo/S00_Calibration/Calib_qualisys.toml",
    "pose2sim-demo/S00_Calibration/Calib_scene.toml",
    "caliscope-4cam/config.toml",
]


def webcam(dist=(-0.338, 0.0967, -0.00135, 0.00316, -0.00375)) -> CameraModel:
    """A strongly distorted 1280×720 webcam (Caliscope's cam_0 intrinsics), 3 m from the origin."""
    cam = CameraModel.looking_at("wide", (1280, 720), 894.5, (0.5, -3.0, 1.5), (0, 0, 1.0), dist=dist)
    K = cam.matrix.copy()
    K[1, 1], K[0, 2], K[1, 2] = 896.9, 624.0, 361.3
    return CameraModel(name=cam.name, size=cam.size, matrix=K, dist=cam.dist, rvec=cam.rvec, tvec=cam.tvec)


def grid_px(cam: CameraModel, step: int = 40, margin: int = 0) -> np.ndarray:
    w, h = cam.size
    xs, ys = np.meshgrid(np.arange(margin, w - margin, step), np.arange(margin, h - margin, step))
    return np.column_stack([xs.ravel(), ys.ravel()]).astype(np.float64)


@pytest.mark.parametrize("cam", [webcam(), webcam(dist=(0, 0, 0, 0, 0)), arc_rig(4)[1]], ids=["distorted", "pinhole", "arc"])
def test_projected_point_lies_on_its_ray(cam):
    rng = np.random.default_rng(1)
    pts = cam.centre + cam.forward * rng.uniform(1.5, 6.0, (50, 1)) + rng.uniform(-0.6, 0.6, (50, 3))
    px = cam.project(pts)
    origin, dirs = cam.rays(px)
    np.testing.assert_allclose(origin, cam.centre)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    v = pts - origin
    off_ray_m = np.linalg.norm(np.cross(v, dirs), axis=1)
    assert off_ray_m.max() < 1e-9
    assert np.all(np.einsum("ij,ij->i", v, dirs) > 0)  # in front, not behind


def test_distortion_and_undistortion_invert_to_a_hundredth_of_a_pixel():
    cam = webcam()
    # The whole image except a thin border, where k1 = -0.34 stops being invertible.
    px = grid_px(cam, step=20, margin=20)
    xy = cam.undistort(px)
    back = cam.project(_camera_points_to_world(cam, np.column_stack([xy, np.ones(len(xy))])))
    err_px = np.linalg.norm(back - px, axis=1)
    assert err_px.max() < 0.01, f"worst round trip {err_px.max():.4f} px"


def _camera_points_to_world(cam: CameraModel, pts_cam: np.ndarray) -> np.ndarray:
    return (pts_cam - cam.tvec) @ cam.R


def test_scaled_camera_matches_resized_pixels():
    cam = arc_rig(3)[0]
    half = cam.scaled(320, 240)
    pts = cam.centre + cam.forward * 3.0 + np.array([[0.2, 0.1, 0.3], [-0.3, 0.0, -0.4]])
    full_px, half_px = cam.project(pts), half.project(pts)
    # cv2.resize maps pixel centres as x' = (x + 0.5) * s - 0.5.
    np.testing.assert_allclose(half_px, (full_px + 0.5) * 0.5 - 0.5, atol=1e-9)
    assert half.size == (320, 240)


def test_looking_at_puts_the_target_at_the_image_centre_and_keeps_up_up():
    cam = CameraModel.looking_at("c", (640, 480), 500.0, (2.0, 3.0, 1.6), (0.0, 0.0, 0.9))
    np.testing.assert_allclose(cam.project(np.array([[0.0, 0.0, 0.9]]))[0], [319.5, 239.5], atol=1e-9)
    above = cam.project(np.array([[0.0, 0.0, 1.5]]))[0]
    assert above[1] < 239.5  # higher in the world is higher in the image (smaller y)
    np.testing.assert_allclose(cam.centre, [2.0, 3.0, 1.6], atol=1e-12)


def test_arc_rig_sees_the_subject_in_every_camera():
    rig = arc_rig(5)
    assert rig.names == [f"cam_{i:02d}" for i in range(5)]
    body = np.array([[0.0, 0.0, 0.05], [0.0, 0.0, 1.75], [0.9, 0.0, 1.4], [-0.9, 0.0, 1.4]])
    for cam in rig:
        assert np.all(cam.to_camera(body)[:, 2] > 0)
        px = cam.project(body)
        assert np.all((px >= 0) & (px < np.array(cam.size))), cam.name
    with pytest.raises(ValueError, match="1 to 16"):
        arc_rig(17)


@pytest.mark.parametrize("relpath", REAL_RIGS)
def test_real_rig_files_round_trip_without_loss(shared_data, relpath, tmp_path):
    path = shared_data / relpath
    rig = Rig.load(path)
    original = tomllib.loads(path.read_text())
    out = tmp_path / "rig.toml"
    rig.dump(out)
    again = tomllib.loads(out.read_text())
    assert again == original
    assert list(again) == list(original)
    for key in original:
        if isinstance(original[key], dict):
            assert list(again[key]) == list(original[key])
    # and the model it gives is the same when read again
    rig2 = Rig.load(out)
    for a, b in zip(rig, rig2):
        np.testing.assert_array_equal(a.matrix, b.matrix)
        np.testing.assert_array_equal(a.rvec, b.rvec)


def test_pose2sim_camera_centres_match_the_published_positions(shared_data):
    rig = Rig.load(shared_data / "pose2sim-demo/S00_Calibration/Calib_qualisys.toml")
    expected = {"cam_01": (1.46, -1.91, 1.90), "cam_02": (2.58, 0.71, 1.69),
                "cam_03": (-3.22, 2.23, 2.09), "cam_04": (-3.76, -1.42, 1.88)}
    for name, centre in expected.items():
        np.testing.assert_allclose(rig[name].centre, centre, atol=0.01)
    assert rig["cam_01"].size == (1088, 1920)
    assert len(rig["cam_01"].dist) == 4


def test_caliscope_matrix_rotation_is_world_to_camera(shared_data):
    rig = Rig.load(shared_data / "caliscope-4cam/config.toml")
    cam1 = rig["cam_1"]  # its optical frame is Caliscope's world frame
    np.testing.assert_allclose(cam1.R, np.eye(3), atol=0.01)
    np.testing.assert_allclose(cam1.centre, 0.0, atol=0.01)
    assert rig["cam_0"].name == "cam_0" and len(rig["cam_0"].dist) == 5


def test_new_rigs_get_zero_padded_keys_and_round_trip(tmp_path):
    rig = arc_rig(12)
    assert [c.key for c in rig][:3] == ["cam_00", "cam_01", "cam_02"]
    rig.dump(tmp_path / "r.toml")
    back = Rig.load(tmp_path / "r.toml")
    for a, b in zip(rig, back):
        assert a.name == b.name and a.size == b.size
        np.testing.assert_array_equal(a.matrix, b.matrix)
        np.testing.assert_array_equal(a.tvec, b.tvec)


GOOD_CAMERA = "size=[640,480]\nmatrix=[[500,0,320],[0,500,240],[0,0,1]]\nrotation=[0,0,0]\ntranslation=[0,0,0]\n"


@pytest.mark.parametrize("text, why", [
    ("[cam_0]\nsize = [640, 480]\nrotation = [0, 0, 0]\n", "cam_0.matrix: missing (the 3×3 camera matrix)"),
    ("[cam_0]\nname='a'\nsize=[640,480]\nmatrix=[[1,0,0],[0,1,0],[0,0,1]]\nrotation=[0,0]\ntranslation=[0,0,0]\n",
     "cam_0.rotation: must be a Rodrigues vector or a 3×3 matrix, got [0.0, 0.0]"),
    ("[cam_0]\nsize=[640,480]\nmatrix=[[0,0,0],[0,1,0],[0,0,1]]\nrotation=[0,0,0]\ntranslation=[0,0,0]\n",
     "cam_0.matrix: must be a 3×3 camera matrix with fx, fy > 0"),
    # rotation and translation are required in the file, though a CameraModel has defaults for them
    ("[cam_0]\nsize=[640,480]\nmatrix=[[500,0,320],[0,500,240],[0,0,1]]\ntranslation=[0,0,0]\n",
     "cam_0.rotation: missing (a Rodrigues vector or a 3×3 matrix, world -> camera)"),
    ("[cam_0]\nsize=[640,480]\nmatrix=[[500,0,320],[0,500,240],[0,0,1]]\nrotation=[0,0,0]\n",
     "cam_0.translation: missing ([tx, ty, tz] m, world -> camera)"),
    ("[cam_0]\n" + GOOD_CAMERA.replace("[640,480]", "[640,true]"), "cam_0.size[1]: expected a number, got True"),
    ("[cam_0]\n" + GOOD_CAMERA.replace("[640,480]", "[640,0]"), "cam_0.size: must be [width, height] > 0"),
    ("[cam_0]\n" + GOOD_CAMERA + "name = 3\n", "cam_0.name: expected a string, got 3"),
    ("[cam_0]\n" + GOOD_CAMERA + "distortions = [0.1, 0]\n", "cam_0.distortions: must have 4, 5, 8, 12 or 14 values"),
    ("[cam_0]\n" + GOOD_CAMERA.replace("translation=[0,0,0]", "translation=[0,0]"),
     "cam_0.translation: must be 3 finite numbers, got [0.0, 0.0]"),
    ("[cam_0]\n" + GOOD_CAMERA.replace("rotation=[0,0,0]", "rotation=[[1,0,0],[0,1,0],[0,0,-1]]"),
     "cam_0.rotation: a 3×3 matrix but not a rotation (not orthonormal, or a mirror)"),
    ("[cam_0]\n" + GOOD_CAMERA + "[cam_1]\nname = 'cam_0'\n" + GOOD_CAMERA,
     "rig has duplicate camera names: ['cam_0', 'cam_0']"),
    ("[metadata]\nerror = 0.0\n", "no camera tables (tables with matrix, rotation, translation)"),
    ("[cam_0\n", "not valid TOML"),
])
def test_bad_rig_files_are_one_line_naming_the_file_and_the_dotted_key(tmp_path, text, why):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        Rig.load(path)
    assert str(exc.value).startswith(f"rig file {path}: {why}"), str(exc.value)


def test_a_camera_tables_other_keys_are_kept_and_written_back(tmp_path):
    text = "[cam_0]\nfisheye = false\nport = 3\nnone = 1\nkey = 'k'\n" + GOOD_CAMERA + "distortions = [0, 0, 0, 0]\n"
    rig = Rig.loads(text, "r.toml")
    cam = rig["cam_0"]
    assert cam.name == "cam_0" and cam.key == "cam_0" and cam.size == (640, 480)
    assert dict(cam.extra) == {"fisheye": False, "port": 3, "none": 1, "key": "k"}
    assert tomllib.loads(rig.dumps()) == tomllib.loads(text)
    assert list(tomllib.loads(rig.dumps())["cam_0"]) == list(tomllib.loads(text)["cam_0"])


def test_missing_rig_file_is_one_line(tmp_path):
    with pytest.raises(ConfigError, match=r"rig file .*nope.toml: not found"):
        Rig.load(tmp_path / "nope.toml")


def test_view_deg_is_the_cameras_bearing_from_the_subjects_facing_positive_to_its_right():
    from hal.calibration import view_deg
    assert [round(view_deg(c), 6) for c in arc_rig(4)] == [60.0, 20.0, -20.0, -60.0]
    assert [round(view_deg(c), 6) for c in arc_rig(5)] == [60.0, 30.0, 0.0, -30.0, -60.0]
    # Facing +x (0°): the camera on the +y side of the arc stands on the subject's left.
    cam = arc_rig(3, facing_deg=0.0)
    assert [round(view_deg(c, facing_deg=0.0), 6) for c in cam] == [60.0, 0.0, -60.0]
    behind = arc_rig(1, facing_deg=270.0)[0]          # on −y, behind a subject facing +y
    assert round(view_deg(behind), 6) == 180.0
    # The subject elsewhere: the bearing is taken from it.
    assert round(view_deg(arc_rig(1)[0], subject_m=(0.0, 10.0)), 6) == 180.0
