"""Joint pose distribution, ball-joint articulation model and cross-vehicle pose consistency."""
import math

import pytest
import torch

from articu_ops.poses import (articulation_angles, ball_joint_transform, body_poses, distribute_pose, rig_vpc_loss,
                              rigid_inverse, rotation_from_ypr, vpc_error, vpc_loss, ypr_from_rotation)
from articu_ops.rig import load_rig
from geometry_cases import rotation
from rig_cases import random_pose, random_rig, truth_from_world, world_trajectory


@pytest.fixture(scope="module")
def articulated():
    return load_rig("articulated_10cam")


def test_rigid_inverse():
    T = random_pose(torch.Generator().manual_seed(0), 5)
    torch.testing.assert_close(rigid_inverse(T) @ T, torch.eye(4, dtype=torch.float64).expand(5, 4, 4))


@pytest.mark.parametrize("seed", range(4))
def test_distributed_pose_is_the_true_camera_motion(seed):
    rig = random_rig(seed)
    slots = (-1, 0, 1)
    W_T_body, _ = world_trajectory(rig, 2, slots, seed=seed)
    motion, _, W_T_cam = truth_from_world(rig, W_T_body, slots, (-1, 1))
    got = distribute_pose(motion, rig)
    for k, tau in enumerate((-1, 1)):  # camera motion straight from where the camera is at t and tau
        want = torch.linalg.inv(W_T_cam[:, slots.index(tau)]) @ W_T_cam[:, 1]
        torch.testing.assert_close(got[:, k], want, atol=1e-10, rtol=1e-10)


def test_paper_example_c5(articulated):
    # Paper: T_C5 = E_C5^-1 T_Lf E_C5.
    T_L = random_pose(torch.Generator().manual_seed(1), 1, 0.1, 1.0)
    T = torch.stack([T_L[0], torch.eye(4, dtype=torch.float64)])[None]
    E5 = articulated.E()[5]
    torch.testing.assert_close(distribute_pose(T, articulated)[0, 5], torch.linalg.inv(E5) @ T_L[0] @ E5)


def test_distribute_pose_gradcheck():
    rig = random_rig(2, n_bodies=2, cams_per_body=2)
    g = torch.Generator().manual_seed(0)
    T = random_pose(g, 3 * rig.n_bodies, 0.3, 1.0).reshape(3, rig.n_bodies, 4, 4).requires_grad_(True)
    E = rig.E().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda T, E: distribute_pose(T, rig, E), (T, E), eps=1e-6, atol=1e-6)


def test_distribute_pose_shape_errors(articulated):
    with pytest.raises(ValueError, match=r"'body_motion' must have shape \(\.\.\., n_bodies=2, 4, 4\)"):
        distribute_pose(torch.eye(4).repeat(3, 1, 1), articulated)
    with pytest.raises(ValueError, match=r"'E' must have shape \(\.\.\., n_cams=10, 4, 4\)"):
        distribute_pose(torch.eye(4).repeat(2, 1, 1), articulated, torch.eye(4).repeat(3, 1, 1))


# ---------------------------------------------------------------- ball joint

def test_ypr_round_trip_and_axes():
    g = torch.Generator().manual_seed(0)
    ypr = (torch.rand(50, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([6.0, 3.0, 6.0], dtype=torch.float64)
    torch.testing.assert_close(ypr_from_rotation(rotation_from_ypr(ypr)), ypr)
    z = torch.tensor([[0.0, 0.0, 0.7]], dtype=torch.float64)
    torch.testing.assert_close(rotation_from_ypr(torch.tensor([[0.7, 0.0, 0.0]], dtype=torch.float64)), rotation(z))


def test_straight_and_turned_articulated_rig_known_answer(articulated):
    psi = torch.tensor([[0.0], [0.3], [-0.5]], dtype=torch.float64)
    P = body_poses(articulated, psi)
    assert P.shape == (3, 2, 4, 4)
    torch.testing.assert_close(P[:, 0], torch.eye(4, dtype=torch.float64).expand(3, 4, 4))
    for k, a in enumerate(psi[:, 0].tolist()):
        # Rear LiDAR: joint centre (-2.5, 0, -1.5) minus the rear's joint offset (2.5, 0, -1.5) turned by yaw a.
        want_t = torch.tensor([-2.5 - 2.5 * math.cos(a), -2.5 * math.sin(a), 0.0], dtype=torch.float64)
        torch.testing.assert_close(P[k, 1, :3, 3], want_t)
        torch.testing.assert_close(P[k, 1, :3, :3], rotation(torch.tensor([[0, 0, a]], dtype=torch.float64))[0])
    # Positive yaw turns the rear body counter-clockwise (its nose points left of the front's x axis).
    assert P[1, 1, 1, 0] > 0


def test_joint_centre_is_shared_and_angles_round_trip():
    rig = random_rig(5, n_bodies=3)
    g = torch.Generator().manual_seed(0)
    angles = (torch.rand(4, 2, 3, generator=g, dtype=torch.float64) - 0.5)
    P = body_poses(rig, angles)
    for j, joint in enumerate(rig.joints):
        p, c = rig.body_index(joint.parent), rig.body_index(joint.child)
        parent_T_child = torch.linalg.inv(P[:, p]) @ P[:, c]
        direct = ball_joint_transform(angles[:, j], joint)
        torch.testing.assert_close(parent_T_child, direct)
        c_c = torch.tensor(joint.centre_in_child + (1.0,), dtype=torch.float64)
        torch.testing.assert_close((direct @ c_c)[:, :3], torch.tensor(joint.centre_in_parent, dtype=torch.float64).expand(4, 3))
        got, gap = articulation_angles(direct, joint)
        torch.testing.assert_close(got, angles[:, j])
        assert gap.abs().max() < 1e-12
        shifted = direct.clone()
        shifted[:, :3, 3] += torch.tensor([0.03, 0.0, -0.04], dtype=torch.float64)
        torch.testing.assert_close(articulation_angles(shifted, joint)[1], torch.full((4,), 0.05, dtype=torch.float64))


def test_body_poses_gradcheck_and_errors(articulated):
    a = torch.tensor([[0.2], [-0.1]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a: body_poses(articulated, a), (a,))
    with pytest.raises(ValueError, match=r"'angles' must have shape \(B, n_joints=1\)"):
        body_poses(articulated, torch.zeros(2, 2, dtype=torch.float64))


# ---------------------------------------------------------------- VPC

def _consistent(seed=0, B=4):
    rig = load_rig("articulated_10cam")
    slots = (-1, 0, 1)
    W_T_body, ref_T_body = world_trajectory(rig, B, slots, seed=seed)
    motion, ref_t, _ = truth_from_world(rig, W_T_body, slots, (-1, 1))
    return rig, motion, ref_t, ref_T_body


def test_vpc_is_zero_for_consistent_motion_with_finite_gradients():
    rig, motion, ref_t, ref_all = _consistent()
    T_f, T_r = motion[:, 0, 0].clone().requires_grad_(True), motion[:, 0, 1].clone().requires_grad_(True)
    Te = vpc_error(T_f, T_r, ref_t[:, 1], ref_all[:, 0, 1])
    torch.testing.assert_close(Te, torch.eye(4, dtype=torch.float64).expand_as(Te), atol=1e-12, rtol=0)
    loss = vpc_loss(T_f, T_r, ref_t[:, 1], ref_all[:, 0, 1])
    assert loss.item() < 1e-10
    gf, gr = torch.autograd.grad(loss, (T_f, T_r))
    assert torch.isfinite(gf).all() and torch.isfinite(gr).all()
    ref_tau = ref_all[:, [0, 2]]
    assert rig_vpc_loss(rig, motion, ref_t, ref_tau).item() < 1e-10


@pytest.mark.parametrize("angle,shift", [(0.1, 0.0), (0.0, 0.2), (0.3, 0.5)])
def test_vpc_known_answer_for_a_perturbed_rear_motion(angle, shift):
    # With consistent inputs and T_r -> T_r D, T_e = D: L = lR * 2 sqrt(2) |sin(a/2)| + lt |t_D|.
    _, motion, ref_t, ref_all = _consistent(1, B=3)
    D = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    D[:, :3, :3] = rotation(torch.tensor([[angle, 0.0, 0.0], [0.0, angle, 0.0], [0.0, 0.0, angle]], dtype=torch.float64))
    D[:, :3, 3] = torch.tensor([shift, 0.0, 0.0], dtype=torch.float64)
    T_r = motion[:, 1, 1] @ D
    loss = vpc_loss(motion[:, 1, 0], T_r, ref_t[:, 1], ref_all[:, 2, 1], lambda_R=2.0, lambda_t=0.5, reduction="none")
    want = 2.0 * 2 * math.sqrt(2) * abs(math.sin(angle / 2)) + 0.5 * shift
    torch.testing.assert_close(loss, torch.full((3,), want, dtype=torch.float64))


def test_vpc_gradcheck_and_reductions():
    g = torch.Generator().manual_seed(3)
    args = [random_pose(g, 3, 0.4, 1.0).requires_grad_(True) for _ in range(4)]
    assert torch.autograd.gradcheck(lambda *a: vpc_loss(*a, lambda_R=1.3, lambda_t=0.7, reduction="none"), args)
    per = vpc_loss(*args, reduction="none")
    torch.testing.assert_close(vpc_loss(*args), per.mean())
    torch.testing.assert_close(vpc_loss(*args, reduction="sum"), per.sum())
    # Batched over extra dimensions and broadcasting a shared cross-vehicle extrinsic.
    T = random_pose(g, 6, 0.4, 1.0).reshape(2, 3, 4, 4)
    assert vpc_loss(T, T, args[2][0].detach(), args[3][0].detach(), reduction="none").shape == (2, 3)


def test_vpc_errors():
    with pytest.raises(ValueError, match=r"argument 'T_r' must have shape \(\.\.\., 4, 4\)"):
        vpc_loss(torch.eye(4), torch.eye(3), torch.eye(4), torch.eye(4))
    with pytest.raises(ValueError, match="reduction"):
        vpc_loss(torch.eye(4), torch.eye(4), torch.eye(4), torch.eye(4), reduction="max")
    with pytest.raises(ValueError, match="must broadcast"):
        vpc_loss(torch.eye(4).repeat(2, 1, 1), torch.eye(4).repeat(3, 1, 1), torch.eye(4), torch.eye(4))
    with pytest.raises(ValueError, match="one body"):
        rig_vpc_loss(load_rig("car_6cam"), torch.eye(4).repeat(1, 1, 1, 1, 1), torch.eye(4)[None, None], torch.eye(4)[None, None, None])
