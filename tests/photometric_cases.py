"""Camera rigs and context sets for the photometric tests: a ring of cameras with
100 deg FoV and overlapping views, smooth random textures and depth in 1-100 m."""
import math

import torch

from geometry_cases import rotation


def ring_intrinsics(n, H, W, fov_deg=100.0, dtype=torch.float64):
    f = (W / 2) / math.tan(math.radians(fov_deg) / 2)
    # Off-centre principal point: keeps projections off integer rows (bilinear kinks) in tests.
    K = torch.tensor([[f, 0, (W - 1) / 2 + 0.21], [0, f, (H - 1) / 2 + 0.37], [0, 0, 1]], dtype=torch.float64)
    return K.expand(n, 3, 3).to(dtype).clone()


def ring_extrinsics(n):
    """rig_T_cam (n,4,4): cameras on a 1 m circle looking outwards, yaw spaced 360/n deg."""
    T = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    for i in range(n):
        yaw = 2 * math.pi * i / n
        T[i, :3, :3] = rotation(torch.tensor([[0.0, yaw, 0.0]], dtype=torch.float64))[0]
        T[i, :3, 3] = torch.tensor([math.sin(yaw), 0.0, math.cos(yaw)], dtype=torch.float64)
    return T


def smooth_field(n, channels, H, W, generator, low=0.0, high=1.0, cells=6):
    coarse = torch.rand(n, channels, cells, cells, generator=generator, dtype=torch.float64)
    field = torch.nn.functional.interpolate(coarse, size=(H, W), mode="bicubic", align_corners=True)
    fine = 0.1 * torch.rand(n, channels, H, W, generator=generator, dtype=torch.float64)
    field = (field + fine - field.amin()) / (field.amax() - field.amin() + 0.1)
    return low + (high - low) * field.clamp(0, 1)


def ring_scene(n_cams=4, H=12, W=16, dtype=torch.float64, seed=0, automask=True, padding=0, mvrc=True,
               with_masks=False, mvrc_padding=None):
    """Targets: n_cams cameras at t. Pool: cameras at t-1, t, t+1 (index slot * n_cams + cam).
    Groups per camera: temporal min (t-1, t+1), spatial mean (ring neighbours at t),
    spatial-temporal min (left neighbour at t-1, t+1), MVRC min (spatial vs spatial-temporal).
    `mvrc_padding` gives the MVRC groups their own padding (default `padding`)."""
    g = torch.Generator().manual_seed(seed)
    K = ring_intrinsics(n_cams, H, W)
    rig_T_cam = ring_extrinsics(n_cams)
    depth = smooth_field(n_cams, 1, H, W, g, 1.0, 100.0)
    pool = smooth_field(3 * n_cams, 3, H, W, g)
    targets = pool[n_cams:2 * n_cams].clone()
    # Rig motion between t and t +- 1 (target rig frame -> source rig frame).
    motion = {}
    for tau, sign in ((0, -1), (2, 1)):
        M = torch.eye(4, dtype=torch.float64)
        M[:3, :3] = rotation(torch.tensor([[0.004, 0.02 * sign, -0.003]], dtype=torch.float64))[0]
        M[:3, 3] = torch.tensor([0.05, 0.02, 0.8 * sign], dtype=torch.float64)
        motion[tau] = M
    motion[1] = torch.eye(4, dtype=torch.float64)

    def src_T_tgt(i, j, slot):
        return torch.linalg.inv(rig_T_cam[j]) @ motion[slot] @ rig_T_cam[i]

    contexts, poses, groups, mvrc_rows = [], [], [], []
    for i in range(n_cams):
        gt = len(groups)
        groups.append([0, 1 if automask else 0, padding])
        for slot in (0, 2):
            contexts.append([i, slot * n_cams + i, gt])
            poses.append(src_T_tgt(i, i, slot))
        gs = len(groups)
        groups.append([1, 0, padding])
        spatial = {}
        for j in ((i - 1) % n_cams, (i + 1) % n_cams):
            spatial[j] = len(contexts)
            contexts.append([i, n_cams + j, gs])
            poses.append(src_T_tgt(i, j, 1))
        gst = len(groups)
        groups.append([0, 0, padding])
        j = (i - 1) % n_cams
        st = []
        for slot in (0, 2):
            st.append(len(contexts))
            contexts.append([i, slot * n_cams + j, gst])
            poses.append(src_T_tgt(i, j, slot))
        if mvrc:
            gm = len(groups)
            groups.append([0, 0, padding if mvrc_padding is None else mvrc_padding])
            for k in st:
                mvrc_rows.append([spatial[j], k, gm])
    C = len(contexts)
    contexts = torch.tensor(contexts, dtype=torch.int64)
    K_c = K[contexts[:, 1] % n_cams]
    K_inv = torch.linalg.inv(K[contexts[:, 0]])
    args = dict(
        target_images=targets.to(dtype), target_depth=depth.to(dtype), source_images=pool.to(dtype),
        contexts=contexts, src_T_tgt=torch.stack(poses).to(dtype), K_src=K_c.to(dtype), K_tgt_inv=K_inv.to(dtype),
        mvrc=torch.tensor(mvrc_rows, dtype=torch.int64).reshape(-1, 3),
        groups=torch.tensor(groups, dtype=torch.int64),
    )
    if with_masks:
        tm = torch.ones(n_cams, 1, H, W, dtype=dtype)
        tm[:, :, : H // 4, : W // 3] = 0
        sm = (torch.rand(3 * n_cams, 1, H, W, generator=g) > 0.2)
        args["target_mask"], args["source_mask"] = tm, sm
    assert C == contexts.shape[0]
    return args


def stack_rigs(scenes):
    """Several rigs in one call: concatenates scenes and offsets their indices."""
    out = {k: [] for k in scenes[0]}
    n = m = c = g = 0
    for s in scenes:
        for k, v in s.items():
            if k == "contexts":
                v = v + torch.tensor([n, m, g])
            elif k == "mvrc":
                v = v + torch.tensor([c, c, g])
            out[k].append(v)
        n += s["target_images"].shape[0]
        m += s["source_images"].shape[0]
        c += s["contexts"].shape[0]
        g += s["groups"].shape[0]
    return {k: torch.cat(v) for k, v in out.items()}


def with_grad(args, dtype=None, device="cpu"):
    """Copies of the inputs on `device`; depth and poses as leaves that require grad."""
    out = {}
    for k, v in args.items():
        v = v.to(device)
        if dtype is not None and v.is_floating_point():
            v = v.to(dtype)
        if k in ("target_depth", "src_T_tgt"):
            v = v.clone().requires_grad_()
        out[k] = v
    return out
