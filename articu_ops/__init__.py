"""articu_ops: fused torch ops for self-supervised surround-view depth (ArticuSurDepth).

Importing the package loads the compiled library (``articu_ops._C``), checks that it
was built against the running torch, and registers the fake kernels that let
``torch.compile`` trace the ops. Ops are available as ``torch.ops.articu.*`` and
through the documented wrappers below.
"""
import torch

from articu_ops._loader import load_library as _load_library

_load_library()

from articu_ops import _fake  # noqa: E402,F401  (registers fake kernels)
from articu_ops.losses import masked_mean  # noqa: E402
from articu_ops.ops import (  # noqa: E402
    IcpResult, context_plan, depth_consistency, depth_to_normals, estimate_normals, icp_multiscale, icp_point_to_plane,
    normal_consistency, normal_terms, photometric_loss, reproject, smoothness, spatial_consistency, SpatialConsistency,
)

__all__ = [
    "depth_to_normals", "reproject", "photometric_loss", "context_plan", "depth_consistency", "normal_consistency", "masked_mean", "icp_point_to_plane", "icp_multiscale",
    "estimate_normals", "smoothness", "normal_terms", "IcpResult", "spatial_consistency", "SpatialConsistency",
    "build_info", "cuda_built",
]


def build_info() -> dict:
    """Versions the extension was compiled against, e.g. ``{'torch': '2.11.0', 'cuda': '13.0'}``."""
    return dict(item.split("=", 1) for item in torch.ops.articu._build_info().split(";"))


def cuda_built() -> bool:
    """True if the CUDA kernels were compiled into the extension."""
    return build_info()["cuda"] != "none"
