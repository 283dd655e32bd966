"""Renderer and synthetic-scene geometry (train/data, articu::render_cameras / render_lidar).

References are independent of the renderer: closed-form ray / plane, box, sphere and
cylinder hits; the articu ops' warping (photometric_loss, reproject) with the true poses;
articu_ops.occlusion's ray-cast body boxes; the trailer model's no-side-slip condition."""
import math

import pytest
import torch

import articu_ops
from articu_ops.occlusion import self_occlusion_masks
from articu_ops.poses import articulation_angles, body_poses, make_pose, rigid_inverse, rotation_from_ypr
from articu_ops.rig import load_rig
from train.data.generate import GeneratorConfig, setup_sequence
from train.data.motion import simulate, swept_points, town_path
from train.data.render import (LABEL_OWN_VEHICLE, LidarConfig, camera_poses, lidar_directions, render_cameras,
                               render_frame, render_lidar)
from train.data.scene import MATERIALS, TAG_BODY, Scene, ego_scene, town

RIG = load_rig("articulated_10cam")


@pytest.fixture(scope="module")
def turning():
    """A short sequence and the frame of its largest articulation."""
    path = town_path(60, seed=3)
    motion = simulate(RIG, path, 100)
    scene = town(path, swept_points(RIG, motion), seed=3)
    k = int(motion.articulation[:, 0].abs().argmax())
    return motion, scene, k


def _one_box_scene(box):
    return Scene(boxes=torch.tensor([box], dtype=torch.float64),
                 box_info=torch.tensor([[MATERIALS["building"], 0, 0]]))


def _looking_along_x(height=1.0):
    # Camera frame (x right, y down, z forward) -> world: forward = +x, right = -y, down = -z.
    R = torch.tensor([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=torch.float64)
    return make_pose(R, torch.tensor([0.0, 0.0, height], dtype=torch.float64))


def test_primitive_depths_match_closed_form():
    H, W = 31, 41
    K = torch.tensor([[20.0, 0, 20], [0, 20.0, 15], [0, 0, 1]], dtype=torch.float64)
    T = _looking_along_x(1.0)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    rays_cam = torch.stack([(u - 20) / 20, (v - 15) / 20, torch.ones_like(u)], -1)
    rays_w = rays_cam @ T[:3, :3].T
    # Ground only: z-depth = h / (-d_z) for rays going down (d has camera z = 1).
    _, depth, tag = render_cameras(Scene(), T[None], K[None], H, W)
    down = rays_w[..., 2] < 0
    expect = torch.where(down, 1.0 / (-rays_w[..., 2]).clamp(min=1e-12), torch.zeros_like(u))
    expect = torch.where(expect <= 250, expect, torch.zeros_like(expect))
    torch.testing.assert_close(depth[0, 0].double(), expect, rtol=1e-5, atol=1e-5)
    assert (tag[0, 0][~down] == -1).all() and (tag[0, 0][down & (expect > 0)] == 0).all()
    # A box face at x = 9, a sphere and a cylinder straight ahead: the centre pixel's depth.
    for scene, depth_centre in [
        (_one_box_scene([10.0, 0.0, 1.0, 2.0, 4.0, 2.0, 0.0]), 9.0),
        (_one_box_scene([10.0, 0.0, 1.0, 2.0, 4.0, 2.0, math.pi / 4]), 10.0 - math.sqrt(2)),  # edge of a 45 deg box
        (Scene(spheres=torch.tensor([[8.0, 0.0, 1.0, 1.5]], dtype=torch.float64),
               sphere_info=torch.tensor([[MATERIALS["foliage"], 0, 0]])), 6.5),
        (Scene(cylinders=torch.tensor([[7.0, 0.0, 0.0, 0.5, 3.0]], dtype=torch.float64),
               cylinder_info=torch.tensor([[MATERIALS["pole"], 0, 0]])), 6.5),
    ]:
        _, depth, _ = render_cameras(scene, T[None], K[None], H, W)
        assert abs(float(depth[0, 0, 15, 20]) - depth_centre) < 1e-5


def test_lidar_ground_ranges_match_closed_form():
    cfg = LidarConfig(beams=8, azimuth_steps=64, elevation_deg=(-30.0, 10.0), max_range=80.0)
    T = make_pose(rotation_from_ypr(torch.tensor([0.3, 0.0, 0.0], dtype=torch.float64)),
                  torch.tensor([5.0, -2.0, 2.0], dtype=torch.float64))
    ranges, tags = render_lidar(Scene(), T[None], cfg)
    dz = lidar_directions(cfg)[..., 2]  # level sensor: world z of the ray = sensor z
    expect = torch.where(dz < 0, 2.0 / (-dz).clamp(min=1e-12), torch.zeros_like(dz))
    expect = torch.where(expect <= 80, expect, torch.zeros_like(expect))
    torch.testing.assert_close(ranges[0], expect, rtol=1e-9, atol=1e-9)
    assert ((tags[0] == 0) == (expect > 0)).all()


def _warp_errors(images_t, depth_t, pool, rows, K, wrong=None):
    """Median photometric error (articu_ops.photometric_loss) over the pixels of each row's
    target that are visible in its source (reproject + source-depth test)."""
    C = len(rows)
    ctx = torch.tensor([[t, s, c] for c, (t, s, _) in enumerate(rows)])
    T = torch.stack([r[2] for r in rows])
    if wrong is not None:
        T = T @ wrong
    n = images_t.shape[0]
    K_src = K[ctx[:, 1] % n]
    K_tgt_inv = torch.linalg.inv(K)[ctx[:, 0]]
    groups = torch.tensor([[1, 0, 0]] * C)
    loss, valid, _ = articu_ops.photometric_loss(images_t.double(), depth_t.double(), pool[0].double(), ctx, T,
                                                 K_src, K_tgt_inv, torch.zeros(0, 3, dtype=torch.long), groups)
    coords, z_src, ok = articu_ops.reproject(depth_t[ctx[:, 0]].double(), K_tgt_inv, T, K_src)
    H, W = depth_t.shape[-2:]
    grid = torch.stack([coords[..., 0] / (W - 1) * 2 - 1, coords[..., 1] / (H - 1) * 2 - 1], -1)
    d_src = torch.nn.functional.grid_sample(pool[1][ctx[:, 1]].double(), grid, mode="nearest", align_corners=True)
    visible = ok & valid & ((d_src - z_src).abs() < 0.03 * z_src) & (depth_t[ctx[:, 0]] > 0)
    return loss, visible


def test_warp_with_true_depth_and_poses_reproduces_images(turning):
    motion, scene, k = turning
    H, W = 96, 160
    K = RIG.intrinsics(H, W)
    frames = []
    for kk in (k, k + 1):
        full = scene + ego_scene(RIG, motion.world_T_body[kk])
        world_T_cam = camera_poses(RIG, motion.world_T_body[kk])
        img, depth, _ = render_cameras(full, world_T_cam, K, H, W, TAG_BODY + RIG.cam_body(), supersample=2)
        frames.append((img, depth, world_T_cam))
    (img0, d0, W0), (img1, d1, W1) = frames
    pool = (torch.cat([img0, img1]), torch.cat([d0, d1]))
    n = RIG.n_cams
    temporal = [(i, n + i, rigid_inverse(W1[i]) @ W0[i]) for i in range(n)]
    spatial = [(i, j, rigid_inverse(W0[j]) @ W0[i]) for i in range(n) for j in range(n) if i != j]
    cross_body = {(i, j) for i in range(n) for j in range(n) if RIG.cam_body()[i] != RIG.cam_body()[j]}
    wrong = make_pose(rotation_from_ypr(torch.tensor([0.02, 0.0, 0.0], dtype=torch.float64)),
                      torch.tensor([0.2, 0.0, 0.0], dtype=torch.float64))
    for name, rows in (("temporal", temporal), ("spatial", spatial)):
        loss, vis = _warp_errors(img0, d0, pool, rows, K)
        loss_w, vis_w = _warp_errors(img0, d0, pool, rows, K, wrong)
        used = vis.flatten(1).sum(1) > 1500  # pairs with a real overlap
        assert used.sum() >= (n if name == "temporal" else 8), name
        if name == "spatial":
            assert any((rows[c][0], rows[c][1]) in cross_body for c in torch.nonzero(used).flatten().tolist())
        good = loss[used][vis[used]].median()
        bad = loss_w[used][(vis & vis_w)[used]].median()
        assert good < 0.02, (name, float(good))
        assert bad > 4 * good, (name, float(good), float(bad))


def test_lidar_points_agree_with_dense_depth(turning):
    motion, scene, k = turning
    H, W = 96, 160
    out = render_frame(RIG, scene, motion.world_T_body[k], H, W, LidarConfig(azimuth_steps=1024))
    K = RIG.intrinsics(H, W)
    E = RIG.E()
    checked = 0
    for c in range(RIG.n_cams):
        b = int(RIG.cam_body()[c])
        for lb in range(RIG.n_bodies):
            # Points of body lb's sweep in camera c: cam <- body b <- world <- body lb.
            cam_T_lidar = rigid_inverse(motion.world_T_body[k, b] @ E[c]) @ motion.world_T_body[k, lb]
            p = out["lidar"][lb].double() @ cam_T_lidar[:3, :3].T + cam_T_lidar[:3, 3]
            p = p[p[:, 2] > 0.5]
            uv = p @ K[c].T
            u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
            ui, vi = u.round().long(), v.round().long()
            inside = (ui >= 1) & (ui < W - 1) & (vi >= 1) & (vi < H - 1)
            p, u, v, ui, vi = p[inside], u[inside], v[inside], ui[inside], vi[inside]
            d = out["depth"][c, 0].double()
            # Smooth pixels only (3x3 depth spread < 3 %), where the camera sees the same surface.
            pad = torch.nn.functional.pad(d[None, None], (1, 1, 1, 1), mode="replicate")
            hi = torch.nn.functional.max_pool2d(pad, 3, 1)[0, 0]
            lo = -torch.nn.functional.max_pool2d(-pad, 3, 1)[0, 0]
            smooth = (lo > 0) & (hi < 1.03 * lo)
            # ... and not where the camera sees the vehicle's other body (the cropped sweeps pass over it).
            sel = smooth[vi, ui] & (out["label"][c, 0][vi, ui] != LABEL_OWN_VEHICLE)
            # Bilinear depth at the exact projection (the surface is locally planar: z is linear in 1/z-space;
            # interpolate inverse depth).
            g = torch.stack([u / (W - 1) * 2 - 1, v / (H - 1) * 2 - 1], -1)[None, None]
            inv = torch.nn.functional.grid_sample((1 / d.clamp(min=1e-6))[None, None], g, align_corners=True)[0, 0, 0]
            z_dense = 1 / inv
            signed = ((z_dense - p[:, 2]) / p[:, 2])[sel]
            seen = signed.abs() < 0.02
            # A point nearer than the camera's surface would be a surface the camera misses; farther
            # ones are occluded for the camera (the sensors sit apart: parallax).
            missed = signed > 0.02
            if len(signed) > 50:
                # The other body's sweep is largely hidden behind that body in cameras facing the joint.
                assert seen.float().mean() > 0.9 if lb == b else seen.sum() > 50, (c, lb, float(seen.float().mean()))
                assert missed.float().mean() < 0.02, (c, lb, float(missed.float().mean()))
                assert signed[seen].abs().median() < 1e-3, (c, lb, float(signed[seen].abs().median()))
                checked += 1
    assert checked >= RIG.n_cams


def test_rendered_self_occlusion_matches_projected_body_boxes(turning):
    motion, scene, k = turning
    assert abs(float(motion.articulation[k, 0])) > math.radians(25)
    H, W = 48, 80
    out = render_frame(RIG, scene, motion.world_T_body[k], H, W, lidar=None)
    rendered = out["label"][:, 0] == LABEL_OWN_VEHICLE
    ref_T_body = body_poses(RIG, motion.articulation[k][None])
    boxes = ~self_occlusion_masks(RIG, ref_T_body, H, W)[0, :, 0]
    inter = (rendered & boxes).flatten(1).sum(1).double()
    union = (rendered | boxes).flatten(1).sum(1).double()
    seen = union > 0
    assert seen.sum() >= 2  # turning: cameras near the joint see the other body
    iou = inter[seen] / union[seen]
    assert iou.min() > 0.97, iou
    # Which cameras: the ones facing the joint (C2, C3 on the rear body front corners, C7, C8 on the front's rear).
    assert set(torch.nonzero(seen).flatten().tolist()) <= {2, 3, 7, 8}


def test_trailer_kinematics_no_side_slip_and_joint_closed():
    # Fine time steps: the chord of a step follows the mid-step heading to second order.
    motion = simulate(RIG, town_path(60, seed=3), 1000, fps=100.0)
    assert motion.articulation.abs().max() > math.radians(25)
    rear = motion.world_T_body[:, 1]
    vel = rear[1:, :2, 3] - rear[:-1, :2, 3]
    heading = torch.atan2(rear[:, 1, 0], rear[:, 0, 0])
    mid = (heading[1:] + heading[:-1]) / 2
    lateral = -vel[:, 0] * mid.sin() + vel[:, 1] * mid.cos()
    assert lateral.abs().max() < 1e-3 * vel.norm(dim=1).max()  # a rigid rear would slip ~0.1
    front_T_rear = rigid_inverse(motion.world_T_body[:, 0]) @ rear
    _, gap = articulation_angles(front_T_rear, RIG.joints[0])
    assert gap.abs().max() < 1e-9


def test_default_path_articulation_reaches_25_degrees():
    cfg = GeneratorConfig()
    for seq in range(2):
        setup = setup_sequence(cfg, seq, 250)
        a = setup.motion.articulation[:, 0]
        assert a.max() > math.radians(25) and a.min() < -math.radians(25), (seq, a.max(), a.min())


def test_render_argument_errors_name_the_argument():
    T = _looking_along_x()[None]
    K = torch.eye(3, dtype=torch.float64)[None]
    s = Scene()
    with pytest.raises(RuntimeError, match="'K'"):
        torch.ops.articu.render_cameras(T, K[0], 4, 4, torch.tensor([-1]), s.boxes, s.cylinders, s.spheres, s.info(),
                                        s.road)
    with pytest.raises(RuntimeError, match="'boxes'"):
        torch.ops.articu.render_cameras(T, K, 4, 4, torch.tensor([-1]), torch.zeros(1, 6, dtype=torch.float64),
                                        s.cylinders, s.spheres, s.info(), s.road)
    with pytest.raises(RuntimeError, match="'info'"):
        torch.ops.articu.render_cameras(T, K, 4, 4, torch.tensor([-1]), torch.ones(1, 7, dtype=torch.float64),
                                        s.cylinders, s.spheres, s.info(), s.road)
    with pytest.raises(RuntimeError, match="'skip_tag'"):
        torch.ops.articu.render_cameras(T, K, 4, 4, torch.tensor([-1, -1]), s.boxes, s.cylinders, s.spheres, s.info(),
                                        s.road)
    with pytest.raises(RuntimeError, match="'world_T_lidar'"):
        torch.ops.articu.render_lidar(T.float(), torch.zeros(2, dtype=torch.float64), 8, torch.tensor([-1]), s.boxes,
                                      s.cylinders, s.spheres, s.info())
