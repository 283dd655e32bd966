"""A tiny exact-geometry rig dataset producing SAMPLE_SPEC dicts, for the trainer's tests.

The two-body vehicle drives along the street of :mod:`articu_ops.synthetic` with a
varying articulation angle; every camera pixel is ray-cast (the other body's box is part
of the scene, the camera's own body is not), coloured by a procedural texture fixed in
world coordinates (so appearance agrees across cameras and time). Depth, poses, masks and
the prior follow exactly from that geometry.
"""
from __future__ import annotations

import math
import os
from functools import lru_cache

import torch

from articu_ops.occlusion import self_occlusion_masks
from articu_ops.poses import body_poses, make_pose, rigid_inverse, rotation_from_ypr
from articu_ops.rig import load_rig
from articu_ops.synthetic import body_boxes_in_world, cast, street_scene

SKY = torch.tensor([0.55, 0.65, 0.85], dtype=torch.float64)


def texture(P: torch.Tensor) -> torch.Tensor:
    """RGB in [0, 1] of world points ``(n, 3)``: a few sinusoids per channel, ~0.5-3 m periods."""
    x, y, z = P.unbind(-1)
    r = 0.5 + 0.22 * torch.sin(2.1 * x + 0.7 * y) + 0.18 * torch.sin(4.3 * z - 1.9 * x + 2.6 * y)
    g = 0.5 + 0.22 * torch.sin(1.3 * x - 2.4 * y + 1.1 * z) + 0.18 * torch.sin(5.1 * y + 3.3 * x)
    b = 0.5 + 0.22 * torch.sin(3.7 * x + 1.6 * z) + 0.18 * torch.sin(2.9 * y - 4.1 * z + 1.2 * x)
    return torch.stack([r, g, b], -1).clamp(0, 1)


class FakeRigDataset(torch.utils.data.Dataset):
    def __init__(self, n_samples: int = 4, height: int = 24, width: int = 40, rig: str = "articulated_10cam",
                 seed: int = 0, taus=(-1, 1), speed: float = 1.2, start: float = -20.0):
        self.rig = load_rig(rig)
        self.height, self.width, self.taus = height, width, tuple(taus)
        self.n, self.seed, self.speed, self.start = n_samples, seed, speed, start
        self.slots = tuple(sorted(set(self.taus) | {0}))
        self.scene = street_scene(seed)
        self.K = self.rig.intrinsics(height, width)
        self.E = self.rig.E()
        self._frames = {}

    def __len__(self):
        return self.n

    # --- vehicle motion: front LiDAR frame in the world, articulation angle
    def angle(self, f: int) -> float:
        return 0.25 * math.sin(0.35 * f + self.seed)

    def world_T_bodies(self, f: int) -> torch.Tensor:
        yaw = 0.04 * math.sin(0.2 * f)
        lidar_h = self.rig.bodies[0].lidar_height or 2.0
        T_front = make_pose(rotation_from_ypr(torch.tensor([yaw, 0.0, 0.0], dtype=torch.float64)),
                            torch.tensor([self.start + self.speed * f, 0.3 * math.sin(0.1 * f), lidar_h], dtype=torch.float64))
        ref_T_body = body_poses(self.rig, torch.tensor([[self.angle(f)]], dtype=torch.float64))[0]
        return T_front @ ref_T_body                                                  # (n_bodies, 4, 4)

    def frame(self, f: int):
        if f in self._frames:
            return self._frames[f]
        rig, H, W = self.rig, self.height, self.width
        W_T_L = self.world_T_bodies(f)
        boxes = rig.body_boxes()
        v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
        pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3)
        cam_body = rig.cam_body().tolist()
        images, depths = [], []
        for c in range(rig.n_cams):
            b = cam_body[c]
            others = [k for k in range(rig.n_bodies) if k != b]
            scene = self.scene.with_boxes(body_boxes_in_world(boxes[others, 0], boxes[others, 1], W_T_L[others]))
            W_T_C = W_T_L[b] @ self.E[c]
            rays = pix @ torch.linalg.inv(self.K[c]).T
            norm = rays.norm(dim=-1, keepdim=True)
            dirs = (rays / norm) @ W_T_C[:3, :3].T
            t = cast(scene, W_T_C[:3, 3], dirs, 150.0)
            hit = torch.isfinite(t)
            P = W_T_C[:3, 3] + dirs * torch.where(hit, t, torch.zeros_like(t))[:, None]
            col = torch.where(hit[:, None], texture(P), SKY.expand_as(P))
            z = torch.where(hit, t / norm[:, 0], torch.zeros_like(t))
            images.append(col.T.reshape(3, H, W))
            depths.append(z.reshape(1, H, W))
        ref_T_body = rigid_inverse(W_T_L[0]) @ W_T_L
        mask = self_occlusion_masks(rig, ref_T_body[None].to(torch.float64), H, W, self.K)[0]
        out = dict(images=torch.stack(images), depth=torch.stack(depths), W_T_L=W_T_L, ref_T_body=ref_T_body,
                   mask=mask, angle=self.angle(f))
        self._frames[f] = out
        return out

    def __getitem__(self, i: int):
        if not 0 <= i < self.n:
            raise IndexError(i)
        ft = i + 1 + max(0, -min(self.taus))
        frames = [self.frame(ft + tau) for tau in self.slots]
        t = self.slots.index(0)
        g = torch.Generator().manual_seed(1000 * self.seed + i)
        n = self.rig.n_cams
        a = 0.5 + 1.5 * torch.rand(len(self.slots), n, 1, 1, 1, generator=g, dtype=torch.float64)
        b = 0.05 * torch.rand(len(self.slots), n, 1, 1, 1, generator=g, dtype=torch.float64)
        depth = torch.stack([fr["depth"] for fr in frames])
        prior = torch.where(depth > 0, a / depth.clamp_min(1e-3), torch.zeros_like(depth)) + b
        dense = frames[t]["depth"]
        lidar = torch.zeros_like(dense)
        lidar[..., ::3, :] = dense[..., ::3, :]
        W_T_L_t = frames[t]["W_T_L"]
        motion = torch.stack([rigid_inverse(self.frame(ft + tau)["W_T_L"]) @ W_T_L_t
                              for tau in self.taus])
        images = torch.stack([fr["images"] for fr in frames])
        f32 = lambda x: x.to(torch.float32)  # noqa: E731
        return dict(
            images=f32(images), images_aug=f32(images), K=f32(self.K), E=f32(self.E),
            ref_T_body=f32(torch.stack([fr["ref_T_body"] for fr in frames])),
            articulation=torch.tensor([[fr["angle"]] for fr in frames], dtype=torch.float32),
            gt_body_motion=f32(motion),
            mask=torch.stack([fr["mask"] for fr in frames]).to(torch.float32),
            prior=f32(prior), depth_gt=f32(dense), depth_lidar=f32(lidar),
            dynamic=torch.zeros_like(f32(dense)), camera_height=f32(self.rig.camera_heights()),
            index=torch.tensor(i, dtype=torch.int64),
        )


@lru_cache(maxsize=4)
def cached_dataset(n_samples=4, height=24, width=40, seed=0) -> FakeRigDataset:
    """The fixture with its rendered frames cached in memory and on disk (temp folder), so
    test processes (the CLI and DDP tests spawn some) render each frame once."""
    import tempfile
    ds = FakeRigDataset(n_samples, height, width, seed=seed)
    path = os.path.join(tempfile.gettempdir(), f"articu_train_fixture_v1_{n_samples}_{height}_{width}_{seed}.pt")
    if os.path.exists(path):
        ds._frames = torch.load(path, weights_only=False)
    else:
        for i in range(len(ds)):
            ds[i]
        tmp = f"{path}.{os.getpid()}"
        torch.save(ds._frames, tmp)
        os.replace(tmp, path)
    return ds


def collate(samples):
    return torch.utils.data.default_collate(samples)


def make_dataset(cfg, split):
    """``--dataset-factory train_fixtures:make_dataset``: the fixture at the config's resolution."""
    n = int(os.environ.get("ARTICU_FAKE_SAMPLES", "4"))
    return cached_dataset(n, cfg.data.height, cfg.data.width, 0 if split == "train" else 1)


def small_config(out, **overrides):
    """A config for CPU tests: ResNet-18, tiny images, full objective (missing ops dropped)."""
    from train.config import Config, apply_overrides
    cfg = Config()
    cfg.data.height, cfg.data.width = 24, 40
    cfg.train.out = str(out)
    cfg.train.log_every = 1000
    cfg.train.image_every = 0
    cfg.train.threads = 2
    apply_overrides(cfg, [f"{k.replace('__', '.')}={v}" for k, v in overrides.items()])
    return cfg
