"""Colour maps, image grids and a dependency-free PNG writer (zlib) for logs and evaluation."""
from __future__ import annotations

import struct
import zlib
from typing import Optional

import torch
from torch import Tensor

# Anchors of a perceptual dark-to-bright map (magma-like), interpolated linearly.
_ANCHORS = torch.tensor([
    [0.001, 0.000, 0.014], [0.231, 0.059, 0.437], [0.550, 0.161, 0.506],
    [0.868, 0.288, 0.409], [0.994, 0.624, 0.427], [0.987, 0.991, 0.750],
])


def colorize(x: Tensor, lo: Optional[float] = None, hi: Optional[float] = None, valid: Optional[Tensor] = None) -> Tensor:
    """``(N, 1, H, W)`` scalars -> ``(N, 3, H, W)`` colours in [0, 1] (invalid pixels black)."""
    x = x.detach().float().cpu()
    ok = torch.isfinite(x) if valid is None else (valid.cpu() != 0) & torch.isfinite(x)
    vals = x[ok]
    lo = float(vals.min()) if lo is None and vals.numel() else (lo or 0.0)
    hi = float(vals.max()) if hi is None and vals.numel() else (hi if hi is not None else 1.0)
    t = ((x - lo) / max(hi - lo, 1e-12)).clamp(0, 1).nan_to_num(0) * (len(_ANCHORS) - 1)
    i0 = t.floor().long().clamp(max=len(_ANCHORS) - 2)
    frac = (t - i0)[..., None]
    rgb = _ANCHORS[i0] * (1 - frac) + _ANCHORS[i0 + 1] * frac            # (N, 1, H, W, 3)
    rgb = rgb[:, 0].permute(0, 3, 1, 2)
    return torch.where(ok.expand_as(rgb), rgb, torch.zeros_like(rgb))


def disparity_colors(depth: Tensor, valid: Optional[Tensor] = None) -> Tensor:
    """Depth shown as inverse depth, scaled per batch (near = bright)."""
    inv = torch.where(depth > 0, 1.0 / depth.clamp_min(1e-6), torch.zeros_like(depth))
    return colorize(inv, 0.0, float(torch.quantile(inv[inv > 0].float().cpu(), 0.95)) if (inv > 0).any() else 1.0, valid)


def normal_colors(normals: Tensor) -> Tensor:
    """Unit normals ``(N, 3, H, W)`` -> RGB ``(n + 1) / 2``; undefined (zero) normals black."""
    n = normals.detach().float().cpu()
    defined = n.abs().sum(1, keepdim=True) > 0
    return torch.where(defined, (n + 1) / 2, torch.zeros_like(n))


def grid(images: Tensor, ncol: int) -> Tensor:
    """``(N, C, H, W)`` -> one ``(C, rows*H, ncol*W)`` mosaic (row-major, black fill)."""
    N, C, H, W = images.shape
    rows = (N + ncol - 1) // ncol
    out = images.new_zeros(C, rows * H, ncol * W)
    for k in range(N):
        r, c = divmod(k, ncol)
        out[:, r * H:(r + 1) * H, c * W:(c + 1) * W] = images[k]
    return out


def write_png(path: str, image: Tensor) -> None:
    """Write ``(3, H, W)`` or ``(1, H, W)`` floats in [0, 1] as an 8-bit PNG (Pillow if present, else zlib)."""
    img = (image.detach().float().cpu().clamp(0, 1) * 255 + 0.5).to(torch.uint8)
    C, H, W = img.shape
    arr = img.permute(1, 2, 0).contiguous()
    try:
        from PIL import Image
        Image.fromarray(arr.numpy().squeeze(-1) if C == 1 else arr.numpy()).save(path)
        return
    except ImportError:
        pass
    write_png_zlib(path, arr)


def write_png_zlib(path: str, arr: Tensor) -> None:
    """``(H, W, C)`` uint8 (C = 1 grey or 3 RGB) as PNG with filter 0 rows, using only zlib."""
    H, W, C = arr.shape
    raw = b"".join(b"\x00" + arr[r].numpy().tobytes() for r in range(H))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    colour_type = {1: 0, 3: 2}[C]
    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", W, H, 8, colour_type, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
    with open(path, "wb") as f:
        f.write(png)
