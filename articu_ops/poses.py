"""Pose side of ArticuSurDepth: rigid-transform helpers, the joint pose distribution,
the ball-joint articulation model and the cross-vehicle pose consistency loss (VPC).

Notation (see :mod:`articu_ops.rig`): ``a_T_b`` maps frame-b points into frame a. A motion
``T^{t tau}`` of a frame maps its points at the target time t into the same frame at the
source time tau (the ``src_T_tgt`` of a temporal warp). ``E = L_T_C`` is a camera's
extrinsic. The paper's cross-vehicle extrinsic ``T_{Li Lj}`` (from the LiDAR frame of
camera i to that of camera j) is ``Lj_T_Li``; in particular ``T_{Lr Lf} = Lf_T_Lr``, the
pose of the rear body in the front body's frame, which is ``ref_T_body[:, 1]`` for the
two-body rig (body 0, the front, is the reference).

Everything is batched over leading dimensions and differentiable with torch autograd.
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from articu_ops._constants import constant
from articu_ops.rig import Joint, Rig


def _check_pose(name: str, T: Tensor, lead: Optional[Tuple[int, ...]] = None, what: str = "(..., 4, 4)"):
    if not isinstance(T, Tensor):
        raise TypeError(f"argument '{name}' must be a tensor of shape {what}, got {type(T).__name__}")
    if T.dim() < 2 or T.shape[-2:] != (4, 4) or (lead is not None and tuple(T.shape[:-2]) != tuple(lead)):
        raise ValueError(f"argument '{name}' must have shape {what}, got {tuple(T.shape)}")
    if not T.is_floating_point():
        raise TypeError(f"argument '{name}' must be a floating-point tensor, got {T.dtype}")


def rigid_inverse(T: Tensor) -> Tensor:
    """Inverse of rigid transforms ``(..., 4, 4)``: ``[R^T, -R^T t]`` (exact for rotations, cheap)."""
    R, t = T[..., :3, :3], T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    top = torch.cat([Rt, -Rt @ t], dim=-1)
    bottom = torch.zeros_like(T[..., 3:, :])
    bottom[..., 3] = 1
    return torch.cat([top, bottom], dim=-2)


def make_pose(R: Tensor, t: Tensor) -> Tensor:
    """``(..., 4, 4)`` from rotations ``(..., 3, 3)`` and translations ``(..., 3)``."""
    top = torch.cat([R, t[..., :, None]], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 3] = 1
    return torch.cat([top, bottom], dim=-2)


def rotation_from_ypr(ypr: Tensor) -> Tensor:
    """``R = Rz(yaw) Ry(pitch) Rx(roll)`` from ``(..., 3)`` radians ``[yaw, pitch, roll]``."""
    y, p, r = ypr.unbind(-1)
    cy, sy, cp, sp, cr, sr = y.cos(), y.sin(), p.cos(), p.sin(), r.cos(), r.sin()
    return torch.stack([
        torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        torch.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)


def ypr_from_rotation(R: Tensor) -> Tensor:
    """Inverse of :func:`rotation_from_ypr` for ``|pitch| < 90 deg``: ``(..., 3)`` radians."""
    yaw = torch.atan2(R[..., 1, 0], R[..., 0, 0])
    pitch = torch.asin((-R[..., 2, 0]).clamp(-1, 1))
    roll = torch.atan2(R[..., 2, 1], R[..., 2, 2])
    return torch.stack([yaw, pitch, roll], -1)


# ---------------------------------------------------------------- joint pose distribution

def distribute_pose(body_motion: Tensor, rig: Rig, E: Optional[Tensor] = None) -> Tensor:
    """Per-camera motions from per-body (LiDAR) motions: ``T_C = E_C^-1 T_L(body of C) E_C``.

    Args:
        body_motion: ``(..., n_bodies, 4, 4)`` motion ``T_L^{t tau}`` of each body's LiDAR frame.
        rig: the rig (camera -> body assignment and extrinsics).
        E: optional ``(n_cams, 4, 4)`` or ``(..., n_cams, 4, 4)`` extrinsics overriding the rig's
            (e.g. to learn them); they get gradients too.

    Returns:
        ``(..., n_cams, 4, 4)`` camera motions ``T_C^{t tau}``, differentiable.
    """
    _check_pose("body_motion", body_motion, what="(..., n_bodies, 4, 4)")
    if body_motion.dim() < 3 or body_motion.shape[-3] != rig.n_bodies:
        raise ValueError(f"argument 'body_motion' must have shape (..., n_bodies={rig.n_bodies}, 4, 4), "
                         f"got {tuple(body_motion.shape)}")
    if E is None:
        E = rig.E(body_motion.dtype, body_motion.device)
    else:
        _check_pose("E", E, what=f"(..., n_cams={rig.n_cams}, 4, 4)")
        if E.dim() < 3 or E.shape[-3] != rig.n_cams:
            raise ValueError(f"argument 'E' must have shape (..., n_cams={rig.n_cams}, 4, 4), got {tuple(E.shape)}")
    T = body_motion.index_select(-3, rig.cam_body(body_motion.device))
    return rigid_inverse(E) @ T @ E


# ---------------------------------------------------------------- ball-joint articulation

def ball_joint_transform(angles: Tensor, joint: Joint) -> Tensor:
    """``parent_T_child`` of a ball joint at the given articulation.

    The joint centre is the same point in both bodies: ``c_p`` in the parent frame and
    ``c_c`` in the child frame. The child is turned about it by ``R(angles) R_rest``, with
    ``R = Rz(yaw) Ry(pitch) Rx(roll)`` in the parent frame's axes (z up), so
    ``x_parent = c_p + R(angles) R_rest (x_child - c_c)``. A positive yaw (the articulation
    angle) turns the child counter-clockwise seen from above.

    Args:
        angles: ``(..., 3)`` ``[yaw, pitch, roll]``, radians; a measured articulation angle
            alone is ``[yaw, 0, 0]`` (:func:`body_poses` accepts yaw-only input).
        joint: a :class:`~articu_ops.rig.Joint` of the rig.

    Returns:
        ``(..., 4, 4)`` ``parent_T_child``, differentiable w.r.t. ``angles``.
    """
    if not isinstance(angles, Tensor) or not angles.is_floating_point() or angles.dim() == 0 or angles.shape[-1] != 3:
        raise ValueError("argument 'angles' must be a floating-point tensor of shape (..., 3) [yaw, pitch, roll], got "
                         + (str(tuple(angles.shape)) if isinstance(angles, Tensor) else type(angles).__name__))
    kw = dict(dtype=angles.dtype, device=angles.device)
    c_p, c_c = constant(joint, "c_p", joint.centre_in_parent, **kw), constant(joint, "c_c", joint.centre_in_child, **kw)
    R = rotation_from_ypr(angles) @ constant(joint, "R", joint.rest_rotation, **kw)
    t = c_p - (R @ c_c[:, None])[..., 0]
    return make_pose(R, t)


def body_poses(rig: Rig, angles: Tensor) -> Tensor:
    """``ref_T_body`` of every body from the joint angles (body 0 is the reference).

    Args:
        angles: ``(B, n_joints)`` yaw angles or ``(B, n_joints, 3)`` [yaw, pitch, roll], radians,
            joints in the rig file's order.

    Returns:
        ``(B, n_bodies, 4, 4)``; entry 0 is the identity. For the two-body rig entry 1 is
        ``Lf_T_Lr``, the paper's ``T_{Lr Lf}``.
    """
    nj = len(rig.joints)
    if angles.dim() not in (2, 3) or angles.shape[1] != nj or (angles.dim() == 3 and angles.shape[2] != 3):
        raise ValueError(f"argument 'angles' must have shape (B, n_joints={nj}) or (B, {nj}, 3), "
                         f"got {tuple(angles.shape)}")
    if angles.dim() == 2:  # yaw only
        angles = torch.stack([angles, torch.zeros_like(angles), torch.zeros_like(angles)], -1)
    B = angles.shape[0]
    poses = [None] * rig.n_bodies
    poses[0] = torch.eye(4, dtype=angles.dtype, device=angles.device).expand(B, 4, 4)
    for joint in rig.joint_order():
        j = rig.joints.index(joint)
        poses[rig.body_index(joint.child)] = poses[rig.body_index(joint.parent)] @ ball_joint_transform(angles[:, j], joint)
    return torch.stack(poses, 1)


def articulation_angles(parent_T_child: Tensor, joint: Joint) -> Tuple[Tensor, Tensor]:
    """Joint angles of a measured ``parent_T_child`` (e.g. from LiDAR ICP) under the ball-joint model.

    Returns:
        ``(angles (..., 3) [yaw, pitch, roll] radians, joint_gap (...))``, where ``joint_gap`` is
        the distance in metres between the joint centre as seen by the parent and by the child
        (``|parent_T_child c_c - c_p|``): zero when the transform is a pure ball-joint motion, a
        consistency check of the registration against the rig's joint position.
    """
    _check_pose("parent_T_child", parent_T_child)
    kw = dict(dtype=parent_T_child.dtype, device=parent_T_child.device)
    R = parent_T_child[..., :3, :3] @ constant(joint, "R", joint.rest_rotation, **kw).T
    c_c = constant(joint, "c_c", joint.centre_in_child, **kw)
    seen = (parent_T_child[..., :3, :3] @ c_c[:, None])[..., 0] + parent_T_child[..., :3, 3]
    return ypr_from_rotation(R), (seen - constant(joint, "c_p", joint.centre_in_parent, **kw)).norm(dim=-1)


# ---------------------------------------------------------------- cross-vehicle pose consistency

def _safe_norm(x: Tensor, dims) -> Tensor:
    # d|x|/dx is undefined at x = 0 (exactly where a consistent pose lands); use 0 there.
    sq = (x * x).sum(dims)
    pos = sq > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def vpc_error(T_f: Tensor, T_r: Tensor, Lf_T_Lr_t: Tensor, Lf_T_Lr_tau: Tensor) -> Tensor:
    """Cross-vehicle pose error ``T_e = (T_Lf^{t tau} T_{LrLf}^t)^-1 (T_{LrLf}^tau T_Lr^{t tau})``.

    Both products map rear-LiDAR points at t into the front-LiDAR frame at tau, once through
    the front body's motion and once through the rear's; ``T_e`` is the identity when the two
    predicted motions and the articulation agree.

    Args:
        T_f, T_r: ``(..., 4, 4)`` predicted motions of the front and rear LiDAR frames (t -> tau).
        Lf_T_Lr_t, Lf_T_Lr_tau: ``(..., 4, 4)`` cross-vehicle extrinsics at t and at tau
            (the paper's ``T_{LrLf}``; from the articulation angle or ICP).
    """
    for n, T in (("T_f", T_f), ("T_r", T_r), ("Lf_T_Lr_t", Lf_T_Lr_t), ("Lf_T_Lr_tau", Lf_T_Lr_tau)):
        _check_pose(n, T)
    try:
        torch.broadcast_shapes(T_f.shape, T_r.shape, Lf_T_Lr_t.shape, Lf_T_Lr_tau.shape)
    except RuntimeError as e:
        raise ValueError(f"vpc: the four poses must broadcast together, got {tuple(T_f.shape)}, {tuple(T_r.shape)}, "
                         f"{tuple(Lf_T_Lr_t.shape)}, {tuple(Lf_T_Lr_tau.shape)}") from e
    return rigid_inverse(T_f @ Lf_T_Lr_t) @ (Lf_T_Lr_tau @ T_r)


def vpc_loss(T_f: Tensor, T_r: Tensor, Lf_T_Lr_t: Tensor, Lf_T_Lr_tau: Tensor, lambda_R: float = 1.0,
             lambda_t: float = 1.0, reduction: str = "mean") -> Tensor:
    """``L_VPC = lambda_R ||R_e - I||_F + lambda_t ||t_e||_2`` of :func:`vpc_error`.

    The norms have zero gradient where they are exactly zero (their subgradient), so a
    consistent batch element contributes no NaN. ``reduction``: ``"mean"`` / ``"sum"`` over
    all leading dimensions, or ``"none"`` for the ``(...)`` per-element losses.
    """
    if reduction not in ("mean", "sum", "none"):
        raise ValueError(f"argument 'reduction' must be 'mean', 'sum' or 'none', got {reduction!r}")
    Te = vpc_error(T_f, T_r, Lf_T_Lr_t, Lf_T_Lr_tau)
    eye = torch.eye(3, dtype=Te.dtype, device=Te.device)
    loss = lambda_R * _safe_norm(Te[..., :3, :3] - eye, (-2, -1)) + lambda_t * _safe_norm(Te[..., :3, 3], (-1,))
    return loss.mean() if reduction == "mean" else loss.sum() if reduction == "sum" else loss


def rig_vpc_loss(rig: Rig, body_motion: Tensor, ref_T_body_t: Tensor, ref_T_body_tau: Tensor,
                 lambda_R: float = 1.0, lambda_t: float = 1.0) -> Tensor:
    """Mean VPC over every joint of the rig and every source time.

    Args:
        body_motion: ``(B, n_taus, n_bodies, 4, 4)`` predicted motions of each body.
        ref_T_body_t: ``(B, n_bodies, 4, 4)`` body poses in the reference body at t.
        ref_T_body_tau: ``(B, n_taus, n_bodies, 4, 4)`` body poses at each source time.
    """
    if not rig.joints:
        raise ValueError(f"rig '{rig.name}' has one body: there is no cross-vehicle pose consistency")
    if body_motion.dim() != 5:
        raise ValueError(f"argument 'body_motion' must have shape (B, n_taus, n_bodies, 4, 4), got {tuple(body_motion.shape)}")
    B, n_tau, nb = body_motion.shape[:3]
    _check_pose("body_motion", body_motion, (B, n_tau, rig.n_bodies), "(B, n_taus, n_bodies, 4, 4)")
    _check_pose("ref_T_body_t", ref_T_body_t, (B, rig.n_bodies), "(B, n_bodies, 4, 4)")
    _check_pose("ref_T_body_tau", ref_T_body_tau, (B, n_tau, rig.n_bodies), "(B, n_taus, n_bodies, 4, 4)")
    losses = []
    inv_t, inv_tau = rigid_inverse(ref_T_body_t), rigid_inverse(ref_T_body_tau)
    for j in rig.joints:
        p, c = rig.body_index(j.parent), rig.body_index(j.child)
        pc_t = (inv_t[:, p] @ ref_T_body_t[:, c])[:, None]           # parent_T_child at t
        pc_tau = inv_tau[:, :, p] @ ref_T_body_tau[:, :, c]          # ... at tau
        losses.append(vpc_loss(body_motion[:, :, p], body_motion[:, :, c], pc_t, pc_tau, lambda_R, lambda_t, "none"))
    return torch.stack(losses).mean()
