"""Writes the default rig files from their nominal geometry: `python articu_ops/rigs/make_rigs.py`.

The numbers are a nominal layout, not a calibration: the paper gives the camera count,
their placement around the two bodies (Fig. 1, 3, Table I), the 100 deg field of view
and the 32-beam LiDARs, but no extrinsics. Replace the JSON with the platform's
calibration when it is available; everything downstream reads only the JSON.
"""
import json
import math
import re
from pathlib import Path

HERE = Path(__file__).resolve().parent


def extrinsic(x, y, z, yaw_deg, pitch_down_deg):
    """E = L_T_C for a camera at (x, y, z) in the LiDAR frame (x fwd, y left, z up) whose
    optical axis points at azimuth `yaw_deg` (counter-clockwise from x), tilted down."""
    psi, th = math.radians(yaw_deg), math.radians(pitch_down_deg)
    zc = (math.cos(th) * math.cos(psi), math.cos(th) * math.sin(psi), -math.sin(th))   # optical axis
    xc = (math.sin(psi), -math.cos(psi), 0.0)                                            # image right
    yc = (zc[1] * xc[2] - zc[2] * xc[1], zc[2] * xc[0] - zc[0] * xc[2], zc[0] * xc[1] - zc[1] * xc[0])  # z x x: down
    R = [[xc[i], yc[i], zc[i]] for i in range(3)]
    r = lambda v: round(v, 12) + 0.0  # noqa: E731  (+0.0 turns -0.0 into 0.0)
    return [[r(R[i][0]), r(R[i][1]), r(R[i][2]), r(t)] for i, t in enumerate((x, y, z))] + [[0.0, 0.0, 0.0, 1.0]]


def pinhole(width, height, hfov_deg):
    f = round((width / 2) / math.tan(math.radians(hfov_deg) / 2), 6)
    return [[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]]


def camera(name, body, pos, yaw, lidar_height, width, height, hfov, pitch=5.0):
    return {
        "name": name, "body": body, "image_size": {"height": height, "width": width},
        "K": pinhole(width, height, hfov), "E": extrinsic(*pos, yaw, pitch),
        "height": round(lidar_height + pos[2], 6),
    }


def articulated_10cam():
    # Two 4.0 x 1.8 m chassis, LiDAR 0.2 m above each roof at 2.0 m, ball joint 0.5 m behind the
    # front body and 0.5 m ahead of the rear one (1 m gap), 0.5 m above the ground.
    lh, W, H, fov = 2.0, 1920, 1080, 100.0
    front = [  # ring clockwise seen from above: front, front-right, rear-right, rear-left, front-left
        ("C5", (2.0, 0.0, -0.4), 0.0), ("C6", (1.6, -0.9, -0.4), -72.0), ("C7", (-1.9, -0.9, -0.4), -144.0),
        ("C8", (-1.9, 0.9, -0.4), 144.0), ("C9", (1.6, 0.9, -0.4), 72.0),
    ]
    rear = [  # ring clockwise: rear, rear-left, front-left, front-right, rear-right
        ("C0", (-2.0, 0.0, -0.4), 180.0), ("C1", (-1.6, 0.9, -0.4), 108.0), ("C2", (1.9, 0.9, -0.4), 36.0),
        ("C3", (1.9, -0.9, -0.4), -36.0), ("C4", (-1.6, -0.9, -0.4), -108.0),
    ]
    cams = {n: camera(n, "rear", p, y, lh, W, H, fov) for n, p, y in rear}
    cams.update({n: camera(n, "front", p, y, lh, W, H, fov) for n, p, y in front})
    box = {"min": [-2.0, -0.9, -2.0], "max": [2.0, 0.9, -0.2]}
    return {
        "name": "articulated_10cam",
        "description": (
            "ArticuSurDepth platform, nominal geometry: two chassis joined by a ball joint, 5 cameras "
            "(100 deg HFoV, 1920x1080) and one 32-beam LiDAR per chassis. C5-C9 on the front body (C5 "
            "front-facing), C0-C4 on the rear body (C0 rear-facing). Written by rigs/make_rigs.py."
        ),
        "bodies": [
            {"name": "front", "lidar": "L_f", "lidar_height": lh, "box": box,
             "ring": [n for n, _, _ in front], "ring_closed": True},
            {"name": "rear", "lidar": "L_r", "lidar_height": lh, "box": box,
             "ring": [n for n, _, _ in rear], "ring_closed": True},
        ],
        "joints": [{"parent": "front", "child": "rear", "centre_in_parent": [-2.5, 0.0, -1.5],
                    "centre_in_child": [2.5, 0.0, -1.5]}],
        # Clockwise around the whole outline; cross-vehicle type k = k cameras in between.
        "perimeter": ["C5", "C6", "C7", "C3", "C4", "C0", "C1", "C2", "C8", "C9"],
        "cameras": [cams[f"C{i}"] for i in range(10)],
    }


def car_6cam():
    # DDAD-like passenger car: one body, six cameras in a ring, LiDAR on the roof at 1.9 m.
    lh, W, H = 1.9, 1936, 1216
    ring = [
        ("CAMERA_01", (1.7, 0.0, -0.45), 0.0, 85.0), ("CAMERA_05", (1.2, -0.9, -0.5), -60.0, 100.0),
        ("CAMERA_07", (-0.6, -0.9, -0.5), -120.0, 100.0), ("CAMERA_09", (-2.0, 0.0, -0.45), 180.0, 100.0),
        ("CAMERA_08", (-0.6, 0.9, -0.5), 120.0, 100.0), ("CAMERA_06", (1.2, 0.9, -0.5), 60.0, 100.0),
    ]
    cams = {n: camera(n, "car", p, y, lh, W, H, f) for n, p, y, f in ring}
    return {
        "name": "car_6cam",
        "description": (
            "DDAD-like six-camera passenger car, nominal geometry (not DDAD's calibration): one body, "
            "ring front, front-right, back-right, back, back-left, front-left. Written by rigs/make_rigs.py."
        ),
        "bodies": [{"name": "car", "lidar": "L", "lidar_height": lh,
                    "box": {"min": [-2.4, -0.95, -1.9], "max": [2.4, 0.95, -0.3]},
                    "ring": [n for n, _, _, _ in ring], "ring_closed": True}],
        "cameras": [cams[n] for n in ("CAMERA_01", "CAMERA_05", "CAMERA_06", "CAMERA_07", "CAMERA_08", "CAMERA_09")],
    }


if __name__ == "__main__":
    for rig in (articulated_10cam(), car_6cam()):
        path = HERE / f"{rig['name']}.json"
        text = json.dumps(rig, indent=1)
        # One line per vector / matrix row: lists of plain numbers or strings are collapsed.
        text = re.sub(r"\[\s+([^\[\]{}]*?)\s+\]", lambda m: "[" + " ".join(m.group(1).split()) + "]", text)
        path.write_text(text + "\n")
        print("wrote", path)
