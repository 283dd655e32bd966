"""Rig files: the default rigs load and are self-consistent; bad files give clear errors."""
import copy
import json
import math

import pytest
import torch

from articu_ops.rig import RIG_DIR, Rig, RigError, load_rig
from rig_cases import random_rig_dict


@pytest.fixture(scope="module")
def articulated():
    return load_rig("articulated_10cam")


def test_default_rigs_load(articulated):
    assert articulated.camera_names == tuple(f"C{i}" for i in range(10))
    assert [b.name for b in articulated.bodies] == ["front", "rear"]
    assert [c.body for c in articulated.cameras] == ["rear"] * 5 + ["front"] * 5
    car = load_rig("car_6cam")
    assert car.n_bodies == 1 and car.n_cams == 6 and car.joints == ()
    assert car.perimeter == car.bodies[0].ring  # one body: the perimeter defaults to its ring
    assert load_rig(RIG_DIR / "car_6cam.json").camera_names == car.camera_names


def test_default_rig_perimeter_follows_the_cameras_around_the_vehicle(articulated):
    # Independent of the file's list: sort the camera centres by azimuth around the joint
    # (straight vehicle) and walk clockwise seen from above, starting at the front camera C5.
    E = articulated.E()
    ref_T_rear = torch.eye(4, dtype=torch.float64)
    j = articulated.joints[0]
    ref_T_rear[:3, 3] = torch.tensor(j.centre_in_parent) - torch.tensor(j.centre_in_child)
    pos = []
    for c in articulated.cameras:
        T = ref_T_rear @ E[c.index] if c.body == "rear" else E[c.index]
        pos.append(T[:3, 3] - torch.tensor(j.centre_in_parent))
    az = {c.name: math.atan2(p[1], p[0]) for c, p in zip(articulated.cameras, pos)}
    clockwise = sorted(az, key=lambda n: (-(az[n] - az["C5"])) % (2 * math.pi))
    assert tuple(clockwise) == articulated.perimeter


def test_camera_heights_and_axes(articulated):
    E = articulated.E()
    # Cameras look outwards and level-ish: optical axis nearly horizontal, image y pointing down.
    assert (E[:, 2, 2].abs() < 0.2).all() and (E[:, 2, 1] < -0.9).all()
    torch.testing.assert_close(articulated.camera_heights(), 2.0 + E[:, 2, 3])


def test_intrinsics_rescale_maps_pixel_centres():
    rig = load_rig("car_6cam")
    H, W = 384, 640
    K0, K1 = rig.K(), rig.intrinsics(H, W)
    X = torch.tensor([[0.3, -0.2, 5.0], [-1.0, 0.5, 9.0]], dtype=torch.float64).T
    for c in rig.cameras:
        p0 = K0[c.index] @ X
        p1 = K1[c.index] @ X
        uv0, uv1 = p0[:2] / p0[2], p1[:2] / p1[2]
        s = torch.tensor([[W / c.width], [H / c.height]], dtype=torch.float64)
        torch.testing.assert_close(uv1, (uv0 + 0.5) * s - 0.5)


def test_round_trip_through_dict(articulated):
    again = Rig.from_dict(json.loads(json.dumps(articulated.to_dict())))
    assert again.to_dict() == articulated.to_dict()
    torch.testing.assert_close(again.E(), articulated.E())


def test_random_rigs_validate():
    for seed in range(10):
        rig = Rig.from_dict(random_rig_dict(seed))
        assert rig.n_cams == len(rig.perimeter)
        assert len(rig.joint_order()) == rig.n_bodies - 1


# ---------------------------------------------------------------- bad files

def _articulated_dict():
    return json.loads((RIG_DIR / "articulated_10cam.json").read_text())


def _edit(fn):
    d = copy.deepcopy(_articulated_dict())
    fn(d)
    return d


def _set(path, value):
    def f(d):
        x = d
        for k in path[:-1]:
            x = x[k]
        x[path[-1]] = value
    return f


def _skew_rotation(d):
    d["cameras"][3]["E"][0][0] += 0.01


def _reflect(d):
    for r in range(3):
        d["cameras"][2]["E"][r][0] *= -1


BAD = {
    "non-orthonormal rotation": (_skew_rotation, r"cameras\[3\] \('C3'\)\.E: rotation is not orthonormal"),
    "reflection": (_reflect, r"cameras\[2\] \('C2'\)\.E: rotation has determinant -1"),
    "unknown body": (_set(["cameras", 4, "body"], "trailer"), r"cameras\[4\] \('C4'\)\.body: unknown body 'trailer'"),
    "negative focal": (_set(["cameras", 0, "K", 0, 0], -800.0), r"cameras\[0\] \('C0'\)\.K: focal lengths"),
    "K last row": (_set(["cameras", 0, "K", 2], [0.0, 0.1, 1.0]), r"\.K: must be upper triangular with last row"),
    "K not 3x3": (_set(["cameras", 1, "K"], [[1, 0, 0], [0, 1, 0]]), r"cameras\[1\] \('C1'\)\.K: must be a 3x3 matrix"),
    "principal point": (_set(["cameras", 0, "K", 0, 2], 5000.0), r"principal point .* outside the 1920x1080 image"),
    "E last row": (_set(["cameras", 5, "E", 3], [0.0, 0.0, 1.0, 1.0]), r"cameras\[5\] \('C5'\)\.E: last row"),
    "E not a number": (_set(["cameras", 5, "E", 0, 3], "x"), r"cameras\[5\] \('C5'\)\.E\[0\]\[3\]: must be a finite number"),
    "image size": (_set(["cameras", 6, "image_size", "width"], 0), r"image_size: height and width must be positive"),
    "camera height": (_set(["cameras", 7, "height"], -1.0), r"\.height: camera height above the ground must be positive"),
    "height vs lidar": (_set(["cameras", 7, "height"], 1.2), r"camera 'C7'.height: 1.2 m disagrees"),
    "duplicate camera": (_set(["cameras", 1, "name"], "C0"), r"duplicate camera name 'C0'"),
    "ring incomplete": (_set(["bodies", 0, "ring"], ["C5", "C6", "C7"]), r"bodies\[0\] \('front'\)\.ring: must list each camera"),
    "perimeter incomplete": (_set(["perimeter"], ["C5", "C6"]), r"perimeter: must list every camera exactly once"),
    "missing perimeter": (lambda d: d.pop("perimeter"), r"perimeter: a rig with several bodies needs 'perimeter'"),
    "joint unknown body": (_set(["joints", 0, "child"], "trailer"), r"joints\[0\]\.child: unknown body 'trailer'"),
    "no joint": (_set(["joints"], []), r"joints: 2 bodies need exactly 1 joint"),
    "joint to root": (lambda d: d["joints"][0].update(parent="rear", child="front"), r"reference body 'front'"),
    "typo field": (lambda d: d["cameras"][0].update(hieght=1.6), r"cameras\[0\]: unknown field\(s\) 'hieght'"),
    "missing field": (lambda d: d["cameras"][0].pop("K"), r"cameras\[0\]: missing field\(s\) 'K'"),
    "empty bodies": (_set(["bodies"], []), r"bodies: must be a non-empty list"),
    "bad box": (_set(["bodies", 1, "box", "max"], [2.0, -1.0, 0.0]), r"bodies\[1\] \('rear'\)\.box: min .* below max"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_rig_file_gives_a_clear_error(tmp_path, case):
    edit, message = BAD[case]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_edit(edit)))
    with pytest.raises(RigError, match=message) as e:
        Rig.from_json(path)
    assert str(path) in str(e.value)  # the message names the file


def test_invalid_json_and_unknown_rig(tmp_path):
    p = tmp_path / "broken.json"
    p.write_text("{ not json")
    with pytest.raises(RigError, match="not valid JSON"):
        Rig.from_json(p)
    with pytest.raises(RigError, match="no rig file 'truck' .*known rigs.*articulated_10cam"):
        load_rig("truck")
