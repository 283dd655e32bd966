"""Dynamic self-occlusion masks against an independent silhouette: the convex hull of the
projected box corners."""
import math

import pytest
import torch

from articu_ops.occlusion import self_occlusion_masks
from articu_ops.poses import body_poses
from articu_ops.rig import Rig, load_rig


def _hull(pts):
    """Convex hull (counter-clockwise) of 2D points, monotone chain."""
    pts = sorted(map(tuple, pts.tolist()))
    cross = lambda o, a, b: (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])  # noqa: E731
    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return torch.tensor(lower[:-1] + upper[:-1], dtype=torch.float64)


def _inside_and_distance(hull, u, v):
    """Pixel centres inside the convex polygon, and each one's distance to its boundary."""
    inside = torch.ones_like(u, dtype=torch.bool)
    dist = torch.full_like(u, math.inf)
    for a, b in zip(hull, torch.roll(hull, -1, 0)):
        e = b - a
        cr = e[0] * (v - a[1]) - e[1] * (u - a[0])
        inside &= cr >= 0
        t = (((u - a[0]) * e[0] + (v - a[1]) * e[1]) / (e @ e)).clamp(0, 1)
        dist = torch.minimum(dist, torch.hypot(u - a[0] - t * e[0], v - a[1] - t * e[1]))
    return inside, dist


def _looking_rig(yaw_cam=0.0):
    """Camera on body 'a' looking along +x at body 'b', whose box sits ~8 m ahead (all in view)."""
    W, H, f = 64, 48, 40.0
    c, s = math.cos(yaw_cam), math.sin(yaw_cam)
    E = [[s, 0.0, c, 0.0], [-c, 0.0, s, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    cam = lambda n, b: {"name": n, "body": b, "image_size": {"height": H, "width": W},  # noqa: E731
                        "K": [[f, 0, 31.5], [0, f, 23.5], [0, 0, 1]], "E": E, "height": 1.5}
    return Rig.from_dict({
        "name": "looking", "cameras": [cam("ca", "a"), cam("cb", "b")],
        "bodies": [{"name": "a", "lidar": "La", "ring": ["ca"], "box": {"min": [-1, -1, -1], "max": [0.5, 1, 0.5]}},
                   {"name": "b", "lidar": "Lb", "ring": ["cb"], "box": {"min": [-1.0, -0.8, -0.6], "max": [1.5, 0.8, 0.4]}}],
        "joints": [{"parent": "a", "child": "b", "centre_in_parent": [4.0, 0.0, 0.0], "centre_in_child": [-4.0, 0.0, 0.0]}],
        "perimeter": ["ca", "cb"],
    })


@pytest.mark.parametrize("yaw_deg", [0.0, 25.0, -40.0])
def test_mask_is_the_projected_box_silhouette(yaw_deg):
    rig = _looking_rig()
    angles = torch.tensor([[math.radians(yaw_deg)]], dtype=torch.float64)
    P = body_poses(rig, angles)
    mask = self_occlusion_masks(rig, P, 48, 64)
    assert mask.shape == (1, 2, 1, 48, 64) and mask.dtype == torch.bool
    # Independent silhouette: the 8 corners of b's box in camera ca, projected, convex hull.
    lo, hi = rig.body_boxes()[1]
    corners = torch.tensor([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])],
                           dtype=torch.float64)
    cam_T_b = torch.linalg.inv(rig.E()[0]) @ P[0, 1]
    X = (cam_T_b @ corners.T)[:3]
    assert (X[2] > 0).all()
    uv = (rig.K()[0] @ X)[:2] / (rig.K()[0] @ X)[2]
    v, u = torch.meshgrid(torch.arange(48, dtype=torch.float64), torch.arange(64, dtype=torch.float64), indexing="ij")
    inside, dist = _inside_and_distance(_hull(uv.T), u, v)
    occluded = ~mask[0, 0, 0]
    agree = (occluded == inside) | (dist < 1e-6)
    assert agree.all()
    assert occluded.sum() >= 40  # a real silhouette, not an empty mask
    # Camera cb sits on b: its own box is never tested, and a is behind it.
    assert mask[0, 1].all()


def test_default_rig_cameras_that_see_the_other_body():
    rig = load_rig("articulated_10cam")
    yaws = torch.tensor([[-0.5], [-0.25], [0.0], [0.25], [0.5]], dtype=torch.float64)
    mask = self_occlusion_masks(rig, body_poses(rig, yaws), 96, 160)
    occluded = (~mask[:, :, 0]).double().mean((-1, -2))       # (5 yaws, 10 cams)
    seen = {rig.camera_names[c] for c in range(10) if occluded[:, c].max() > 0.01}
    # The paper's Fig. 7: C2, C3, C7, C8 see the other vehicle; the outward cameras never do.
    assert seen == {"C2", "C3", "C7", "C8"}
    # A positive angle turns the rear body counter-clockwise about the joint, which swings its
    # length (behind the joint) to the right: into the view of the right-hand cameras C7 (front
    # body) and C3 (rear body, seeing the front body turn the other way), out of C8's and C2's.
    # The straight vehicle is left-right symmetric.
    for right, left in (("C7", "C8"), ("C3", "C2")):
        r, l = rig.camera_index(right), rig.camera_index(left)
        assert occluded[4, r] > occluded[3, r] > occluded[2, r] > occluded[1, r] > occluded[0, r]
        assert occluded[0, l] > occluded[2, l] > occluded[4, l]
        assert abs(float(occluded[2, r] - occluded[2, l])) < 1e-3


def test_points_on_the_other_box_land_in_masked_pixels():
    rig = load_rig("articulated_10cam")
    P = body_poses(rig, torch.tensor([[0.3]], dtype=torch.float64))
    H, W = 120, 200
    mask = self_occlusion_masks(rig, P, H, W, margin=0.02)
    K = rig.intrinsics(H, W)
    lo, hi = rig.body_boxes()[1]
    g = torch.Generator().manual_seed(0)
    # Points on the faces of the rear box, in the rear frame.
    pts = lo + (hi - lo) * torch.rand(4000, 3, generator=g, dtype=torch.float64)
    face = torch.randint(0, 3, (4000,), generator=g)
    side = torch.randint(0, 2, (4000,), generator=g).bool()
    pts[torch.arange(4000), face] = torch.where(side, hi[face], lo[face])
    for name in ("C7", "C8"):
        c = rig.camera_index(name)
        X = (torch.linalg.inv(rig.E()[c]) @ P[0, 1] @ torch.cat([pts, torch.ones(4000, 1, dtype=torch.float64)], 1).T)[:3]
        uv = (K[c] @ X)[:2] / (K[c] @ X)[2]
        ok = (X[2] > 0.1) & (uv[0] >= 0) & (uv[0] <= W - 1) & (uv[1] >= 0) & (uv[1] <= H - 1)
        px = uv[:, ok].round().long()
        assert ok.sum() > 100
        occ = (~mask[0, c]).double()
        near = torch.nn.functional.max_pool2d(occ[None], 3, 1, 1)[0, 0] > 0   # rounding at the silhouette edge
        assert near[px[1], px[0]].all()
        assert occ[0, px[1], px[0]].mean() > 0.95


def test_static_masks_combine():
    rig = _looking_rig()
    P = body_poses(rig, torch.zeros(2, 1, dtype=torch.float64))
    dyn = self_occlusion_masks(rig, P, 48, 64)
    static = torch.ones(2, 48, 64, dtype=torch.bool)
    static[:, 40:] = False                                         # the own bonnet, say
    both = self_occlusion_masks(rig, P, 48, 64, static_masks=static)
    assert torch.equal(both, dyn & static[None, :, None])
    soft = torch.full((2, 1, 48, 64), 0.5, dtype=torch.float64)
    torch.testing.assert_close(self_occlusion_masks(rig, P, 48, 64, static_masks=soft), 0.5 * dyn.double())


def test_errors_name_the_argument():
    rig = load_rig("articulated_10cam")
    with pytest.raises(ValueError, match=r"'ref_T_body' must have shape \(B, n_bodies=2, 4, 4\)"):
        self_occlusion_masks(rig, torch.eye(4)[None], 10, 10)
    with pytest.raises(ValueError, match="'static_masks' must have shape"):
        self_occlusion_masks(rig, body_poses(rig, torch.zeros(1, 1)), 10, 10, static_masks=torch.ones(10, 5, 5))
    with pytest.raises(ValueError, match="'K' must have shape"):
        self_occlusion_masks(rig, body_poses(rig, torch.zeros(1, 1)), 10, 10, K=torch.eye(3).repeat(3, 1, 1))
