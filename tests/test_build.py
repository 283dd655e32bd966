"""The built extension: versions, registrations, and the import-time mismatch check."""
import pytest
import torch

import articu_ops
from articu_ops import _loader


def test_build_info_matches_running_torch():
    info = articu_ops.build_info()
    assert info["torch"] == torch.__version__.split("+")[0]
    if articu_ops.cuda_built():
        assert info["cuda"] == torch.version.cuda


def test_every_op_has_cpu_and_cuda_kernels_when_built():
    for name in ["depth_to_normals", "_depth_to_normals_backward", "reproject", "_reproject_backward",
                 "photometric_loss", "_photometric_loss_backward", "depth_consistency", "_depth_consistency_backward",
                 "normal_consistency", "_normal_consistency_backward", "spatial_consistency",
                 "_spatial_consistency_backward"]:
        keys = torch._C._dispatch_dump(f"articu::{name}")
        assert "CPU:" in keys, name
        if articu_ops.cuda_built():
            assert "CUDA:" in keys, name
        if not name.startswith("_"):
            assert "Autograd" in keys, name


def test_version_mismatch_is_reported_with_the_fix(monkeypatch):
    monkeypatch.setattr(torch, "__version__", "9.9.9")
    with pytest.raises(ImportError, match="built against torch .* but torch 9.9.9 is running.*setup.sh"):
        _loader.load_library()


def test_cpu_only_ops_are_registered():
    # ICP and normal estimation are calibration tools, the renderer makes ground truth: CPU only
    # (no autograd, no CUDA kernel).
    for name in ["icp_point_to_plane", "estimate_normals", "render_cameras", "render_lidar"]:
        keys = torch._C._dispatch_dump(f"articu::{name}")
        assert "CPU:" in keys, name
