"""Random rigs and world trajectories the rig-geometry tests share.

Ground truth here is built from world poses only (where every sensor is at every
time), never from the composition formulas under test.
"""
import math

import torch

from articu_ops.rig import Rig
from geometry_cases import rotation


def random_rotation(g, n=1, max_angle=math.pi):
    axis = torch.randn(n, 3, generator=g, dtype=torch.float64)
    axis = axis / axis.norm(dim=1, keepdim=True)
    angle = max_angle * torch.rand(n, 1, generator=g, dtype=torch.float64)
    return rotation(axis * angle)


def random_pose(g, n=1, max_angle=math.pi, shift=2.0):
    T = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    T[:, :3, :3] = random_rotation(g, n, max_angle)
    T[:, :3, 3] = shift * (2 * torch.rand(n, 3, generator=g, dtype=torch.float64) - 1)
    return T


def random_rig_dict(seed=0, n_bodies=None, cams_per_body=None):
    """A valid rig file dict with random bodies, cameras (K, E), joints and perimeter."""
    g = torch.Generator().manual_seed(seed)
    nb = n_bodies or int(torch.randint(1, 4, (1,), generator=g))
    bodies, cameras, joints = [], [], []
    k = 0
    for b in range(nb):
        nc = cams_per_body or int(torch.randint(2, 6, (1,), generator=g))
        names = [f"cam{k + i}" for i in range(nc)]
        k += nc
        bodies.append({"name": f"body{b}", "lidar": f"L{b}", "ring": names,
                       "ring_closed": bool(torch.rand(1, generator=g) < 0.7),
                       "box": {"min": [-2.0, -1.0, -2.0], "max": [2.0, 1.0, -0.3]}})
        for n in names:
            W, H = int(torch.randint(20, 60, (1,), generator=g)), int(torch.randint(16, 40, (1,), generator=g))
            f = float(0.6 + torch.rand(1, generator=g)) * W
            E = random_pose(g)[0]
            cameras.append({
                "name": n, "body": f"body{b}", "image_size": {"height": H, "width": W},
                "K": [[f, 0.0, (W - 1) / 2 + 0.3], [0.0, f * 1.02, (H - 1) / 2 - 0.2], [0.0, 0.0, 1.0]],
                "E": E.tolist(), "height": 1.0 + float(torch.rand(1, generator=g)),
            })
        if b > 0:
            parent = int(torch.randint(0, b, (1,), generator=g))
            joints.append({"parent": f"body{parent}", "child": f"body{b}",
                           "centre_in_parent": (2 * torch.rand(3, generator=g, dtype=torch.float64) - 1).tolist(),
                           "centre_in_child": (2 * torch.rand(3, generator=g, dtype=torch.float64) - 1).tolist(),
                           "rest_rotation": random_rotation(g, 1, 0.3)[0].tolist()})
    order = torch.randperm(len(cameras), generator=g).tolist()
    d = {"name": f"random{seed}", "bodies": bodies, "cameras": cameras, "joints": joints,
         "perimeter": [cameras[i]["name"] for i in order]}
    return d


def random_rig(seed=0, **kw) -> Rig:
    return Rig.from_dict(random_rig_dict(seed, **kw), source=f"random_rig({seed})")


def world_trajectory(rig: Rig, B, slots, seed=0, max_angle=0.3, shift=1.0):
    """World poses of every body at every time slot: ``W_T_body (B, n_slots, n_bodies, 4, 4)``.

    The reference body moves freely; every other body gets its own pose relative to it at
    each time (the articulation changes from frame to frame).
    """
    g = torch.Generator().manual_seed(seed)
    S, nb = len(slots), rig.n_bodies
    W_T_ref = random_pose(g, B * S, max_angle, shift * 3).reshape(B, S, 4, 4)
    ref_T_body = random_pose(g, B * S * nb, max_angle, shift).reshape(B, S, nb, 4, 4)
    ref_T_body[:, :, 0] = torch.eye(4, dtype=torch.float64)
    return W_T_ref[:, :, None] @ ref_T_body, ref_T_body


def truth_from_world(rig: Rig, W_T_body, slots, taus):
    """True inputs of the composition and the world pose of every camera at every slot.

    Returns ``(body_motion (B, n_taus, nb, 4, 4), ref_T_body_t (B, nb, 4, 4), W_T_cam (B, S, n_cams, 4, 4))``.
    """
    t = slots.index(0)
    inv = torch.linalg.inv
    motion = torch.stack([inv(W_T_body[:, slots.index(tau)]) @ W_T_body[:, t] for tau in taus], 1)
    ref_T_body_t = inv(W_T_body[:, t, :1]) @ W_T_body[:, t]
    W_T_cam = W_T_body[:, :, rig.cam_body()] @ rig.E()
    return motion, ref_T_body_t, W_T_cam
