"""Ground-truth loaders: every format round-trips to the same cam_from_world OpenCV poses."""

import json
from pathlib import Path

import numpy as np
import pytest

from glob3r_ns.evaluation.ground_truth import (
    OPENGL_TO_OPENCV,
    load_ground_truth,
    load_tum,
)
from glob3r_ns.geometry import so3_exp

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _random_poses(n: int, seed: int = 0, angle_scale: float = 1.0):
    rng = np.random.default_rng(seed)
    R = so3_exp(rng.standard_normal((n, 3)) * angle_scale)  # cam_from_world
    t = rng.standard_normal((n, 3)) * 2
    return R, t


def _c2w(R, t):
    Rc = np.swapaxes(R, 1, 2)
    return Rc, -np.einsum("nij,nj->ni", Rc, t)


def _rot_to_quat_xyzw(R):
    """Rotation -> unit quaternion (x, y, z, w); stable for rotation angles well below pi."""
    w = np.sqrt(max(1e-12, 1 + np.trace(R))) / 2
    x = (R[2, 1] - R[1, 2]) / (4 * w)
    y = (R[0, 2] - R[2, 0]) / (4 * w)
    z = (R[1, 0] - R[0, 1]) / (4 * w)
    return np.array([x, y, z, w])


def test_transforms_json_round_trip(tmp_path):
    R, t = _random_poses(6)
    Rc, c = _c2w(R, t)
    frames = []
    for k in range(6):
        m = np.eye(4)
        m[:3, :3] = Rc[k] @ OPENGL_TO_OPENCV  # OpenCV -> OpenGL camera axes
        m[:3, 3] = c[k]
        frames.append({"file_path": f"images/frame_{k + 1}.png", "transform_matrix": m.tolist()})
    frames[2]["fl_x"] = 700.0  # per-frame override
    meta = {"fl_x": 500.0, "fl_y": 510.0, "cx": 320.0, "cy": 240.0, "w": 640, "h": 480, "k1": 0.01}
    meta["frames"] = frames[::-1]  # file order must not matter
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    gt = load_ground_truth(tmp_path)  # a folder with transforms.json
    assert gt.names == [f"frame_{k + 1}.png" for k in range(6)]
    np.testing.assert_allclose(gt.poses.R, R, atol=1e-12)
    np.testing.assert_allclose(gt.poses.t, t, atol=1e-12)
    assert gt.poses.registered.all()
    np.testing.assert_allclose(gt.cameras.params[0], [500, 510, 320, 240, 0.01, 0, 0, 0])
    assert gt.cameras.params[2, 0] == 700.0
    np.testing.assert_array_equal(gt.cameras.sizes[0], [640, 480])
    np.testing.assert_allclose(gt.focals[1], 505.0)


def test_blender_camera_angle_x(tmp_path):
    R, t = _random_poses(2)
    Rc, c = _c2w(R, t)
    frames = []
    for k in range(2):
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = Rc[k] @ OPENGL_TO_OPENCV, c[k]
        frames.append({"file_path": f"./train/r_{k}", "transform_matrix": m.tolist()})
    path = tmp_path / "transforms_train.json"
    path.write_text(json.dumps({"camera_angle_x": 2 * np.arctan(0.5), "w": 800, "h": 800, "frames": frames}))
    gt = load_ground_truth(path)
    assert gt.cameras.params[0, 0] == pytest.approx(800.0)  # f = w / 2 / tan(angle / 2)
    assert gt.names == ["r_0", "r_1"]


def test_tum_round_trip_and_association(tmp_path):
    R, t = _random_poses(5, seed=1, angle_scale=0.5)  # angles < pi: quaternion w stays > 0
    Rc, c = _c2w(R, t)
    stamps = 1000.0 + np.arange(5) * 0.5
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for k in range(5):
        q = _rot_to_quat_xyzw(Rc[k])
        lines.append(" ".join(f"{v:.9f}" for v in [stamps[k] + 0.004, *c[k], *q]))
    (tmp_path / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    rgb = tmp_path / "rgb"
    rgb.mkdir()
    names = [f"{s:.6f}.png" for s in stamps] + ["2000.000000.png"]  # the last has no pose
    for n in names:
        (rgb / n).write_bytes(b"")
    gt = load_ground_truth(tmp_path / "groundtruth.txt")  # names from the rgb/ folder
    assert gt.names == names[:5]
    np.testing.assert_allclose(gt.poses.R, R, atol=1e-8)
    np.testing.assert_allclose(gt.poses.t, t, atol=1e-7)
    assert gt.cameras is None
    # a tighter window than the 4 ms offset drops every image
    with pytest.raises(ValueError, match="within"):
        load_tum(tmp_path / "groundtruth.txt", names, max_time_difference=0.001)
    with pytest.raises(ValueError, match="timestamps"):
        load_tum(tmp_path / "groundtruth.txt", ["frame_0001.png"])


def test_kitti_round_trip(tmp_path):
    R, t = _random_poses(4, seed=2)
    Rc, c = _c2w(R, t)
    rows = [
        " ".join(f"{v:.12e}" for v in np.concatenate([Rc[k], c[k][:, None]], 1).ravel()) for k in range(4)
    ]
    (tmp_path / "00.txt").write_text("\n".join(rows) + "\n")
    gt = load_ground_truth(tmp_path / "00.txt")
    assert gt.names == ["000000.png", "000001.png", "000002.png", "000003.png"]
    np.testing.assert_allclose(gt.poses.R, R, atol=1e-10)
    np.testing.assert_allclose(gt.poses.t, t, atol=1e-10)
    gt2 = load_ground_truth(tmp_path / "00.txt", image_names=[f"seq/{k}.jpg" for k in range(4)])
    assert gt2.names == ["0.jpg", "1.jpg", "2.jpg", "3.jpg"]
    with pytest.raises(ValueError, match="4 poses but 2"):
        load_ground_truth(tmp_path / "00.txt", image_names=["a.png", "b.png"])


def test_colmap_text_model_round_trip(tmp_path):
    R, t = _random_poses(3, seed=4, angle_scale=0.5)
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text("1 SIMPLE_RADIAL 640 480 520.0 320.0 240.0 0.02\n")
    lines = []
    for k in range(3):
        x, y, z, w = _rot_to_quat_xyzw(R[k])
        lines += [f"{k + 1} {w} {x} {y} {z} {t[k, 0]} {t[k, 1]} {t[k, 2]} 1 img{k}.jpg", ""]
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    (model / "points3D.txt").write_text("")
    gt = load_ground_truth(tmp_path)  # finds sparse/0
    assert gt.names == ["img0.jpg", "img1.jpg", "img2.jpg"]
    np.testing.assert_allclose(gt.poses.R, R, atol=1e-9)
    np.testing.assert_allclose(gt.poses.t, t, atol=1e-9)
    np.testing.assert_allclose(gt.cameras.params[1], [520, 520, 320, 240, 0.02, 0, 0, 0])


def test_unknown_inputs_raise(tmp_path):
    (tmp_path / "weird.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="unknown ground-truth format"):
        load_ground_truth(tmp_path / "weird.txt")
    with pytest.raises(FileNotFoundError, match="not found"):
        load_ground_truth(tmp_path / "missing.json")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="neither"):
        load_ground_truth(tmp_path / "empty")


@pytest.mark.realdata
def test_tum_formats_agree_on_shared_data():
    folder = DATA / "tum_fr3_long_office"
    if not folder.exists():
        pytest.skip(f"{folder} absent (shared data sets are not part of the repository)")
    a = load_ground_truth(folder / "transforms.json")
    b = load_ground_truth(folder / "groundtruth_subset.txt")
    assert a.names == b.names and len(a) == 17
    # the files store 4 decimals: agreement to rounding
    np.testing.assert_allclose(a.poses.R, b.poses.R, atol=1e-3)
    np.testing.assert_allclose(a.centers, b.centers, atol=1e-3)
    np.testing.assert_allclose(a.cameras.params[0, :4], [535.4, 539.2, 320.1, 247.6])
