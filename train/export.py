"""Export the depth network of a checkpoint to TorchScript and ONNX: ``python -m train.export``.

    python -m train.export --checkpoint RUN/checkpoints/last.pt --out DIR [--height H --width W]

Writes into ``DIR``:

* ``depth.pt``: TorchScript (traced) module ``forward(images (N, 3, H, W) float32 RGB in [0, 1],
  K (N, 3, 3) float32 intrinsics of those images) -> depth (N, 1, H, W)`` metric z-depth in metres;
  load it with ``torch.jit.load`` or libtorch's ``torch::jit::load`` (``examples/cpp``);
* ``depth.onnx``: the same graph in ONNX (inputs ``images``, ``K``; output ``depth``), checked
  against PyTorch with onnxruntime when it is installed;
* ``intrinsics.txt``: one line per camera of the rig, ``name H W fx 0 cx 0 fy cy 0 0 1``
  (what the C++ example reads); ``export.json``: resolution, cameras, files, the check's error.

The graph is traced at ``H x W`` (default the checkpoint's ``data.height`` x ``data.width``): the
padding to a multiple of 32 is fixed for that size, so feed images of exactly that size. The
batch size is free in both (one image per camera is the usual batch).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any, Dict, Optional

import torch
import torch.nn as nn
from torch import Tensor


class DepthModule(nn.Module):
    """The depth network alone: images and their intrinsics in, metric depth out."""

    def __init__(self, depth_net: nn.Module):
        super().__init__()
        self.net = depth_net

    def forward(self, images: Tensor, K: Tensor) -> Tensor:
        disp = self.net(images)[0]
        return self.net.depth(disp, K, images.shape[-1])


def _atomic_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}{path.suffix}")


def export_torchscript(module: DepthModule, example, path: Path) -> torch.jit.ScriptModule:
    import warnings
    with torch.no_grad(), warnings.catch_warnings():
        # The shape checks of the padding become constants: the graph is for this input size (documented).
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        traced = torch.jit.trace(module, example, check_trace=False)
    tmp = _atomic_path(path)
    traced.save(str(tmp))
    os.replace(tmp, path)
    return traced


def export_onnx(module: DepthModule, example, path: Path, opset: int = 18, dynamo: bool = True) -> None:
    """ONNX through torch.export (``dynamo=True``, needs onnxscript) or the TorchScript-based exporter;
    batch dimension dynamic."""
    tmp = _atomic_path(path)
    with torch.no_grad():
        if dynamo:
            batch = torch.export.Dim("batch", min=1, max=64)
            torch.onnx.export(module, example, str(tmp), input_names=["images", "K"], output_names=["depth"],
                              dynamic_shapes={"images": {0: batch}, "K": {0: batch}}, opset_version=opset,
                              dynamo=True, external_data=False, verbose=False)
        else:
            torch.onnx.export(module, example, str(tmp), input_names=["images", "K"], output_names=["depth"],
                              dynamic_axes={"images": {0: "batch"}, "K": {0: "batch"}, "depth": {0: "batch"}},
                              opset_version=opset, dynamo=False)
    os.replace(tmp, path)


def onnx_max_error(path: Path, example, reference: Tensor) -> float:
    """Largest relative difference between onnxruntime's output and ``reference``."""
    import onnxruntime as ort
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    out = sess.run(["depth"], {"images": example[0].numpy(), "K": example[1].numpy()})[0]
    return float(((torch.from_numpy(out) - reference).abs() / reference.abs().clamp_min(1e-6)).max())


def export(checkpoint: str, out: str, height: Optional[int] = None, width: Optional[int] = None,
           onnx: bool = True, check: bool = True, dynamo: bool = True) -> Dict[str, Any]:
    """Write the files listed in the module docstring; returns what ``export.json`` holds."""
    from train.checkpoint import load_model
    from train.data.format import write_json_atomic, write_text_atomic
    model, cfg = load_model(checkpoint, device="cpu")
    rig = model.rig
    H, W = int(height or cfg.data.height), int(width or cfg.data.width)
    if H <= 0 or W <= 0:
        raise ValueError(f"export: 'height' and 'width' must be positive, got {H} x {W}")
    module = DepthModule(model.depth_net).eval()
    K = rig.intrinsics(H, W, torch.float32)
    g = torch.Generator().manual_seed(0)
    example = (torch.rand(rig.n_cams, 3, H, W, generator=g), K)
    outdir = Path(out)
    outdir.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        reference = module(*example)
    traced = export_torchscript(module, example, outdir / "depth.pt")
    with torch.no_grad():
        ts_err = float(((traced(*example) - reference).abs() / reference.abs()).max())
    info: Dict[str, Any] = {"checkpoint": str(checkpoint), "rig": rig.name, "cameras": list(rig.camera_names),
                            "height": H, "width": W, "torchscript": "depth.pt", "torchscript_max_rel_error": ts_err,
                            "inputs": {"images": "(N, 3, H, W) float32 RGB in [0, 1]", "K": "(N, 3, 3) float32"},
                            "output": {"depth": "(N, 1, H, W) float32 metres"}, "intrinsics": "intrinsics.txt"}
    lines = [f"{name} {H} {W} " + " ".join(f"{float(v):.9g}" for v in K[c].flatten()) for c, name in enumerate(rig.camera_names)]
    write_text_atomic(outdir / "intrinsics.txt", "\n".join(lines) + "\n")
    if onnx:
        export_onnx(module, example, outdir / "depth.onnx", dynamo=dynamo)
        info["onnx"] = "depth.onnx"
        if check:
            try:
                info["onnx_max_rel_error"] = onnx_max_error(outdir / "depth.onnx", example, reference)
            except ImportError:
                info["onnx_max_rel_error"] = None     # onnxruntime not installed: unchecked
    write_json_atomic(outdir / "export.json", info)
    return info


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.export", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--height", type=int, help="input height (default: the checkpoint's data.height)")
    p.add_argument("--width", type=int, help="input width (default: the checkpoint's data.width)")
    p.add_argument("--no-onnx", action="store_true", help="TorchScript only")
    p.add_argument("--onnx-legacy", action="store_true", help="the TorchScript-based ONNX exporter (no onnxscript)")
    args = p.parse_args(argv)
    try:
        info = export(args.checkpoint, args.out, args.height, args.width, onnx=not args.no_onnx,
                      dynamo=not args.onnx_legacy)
    except (FileNotFoundError, ValueError) as e:
        print(f"export: error: {e}", file=sys.stderr)
        return 2
    err = info.get("onnx_max_rel_error")
    print(f"export: {args.out}: depth.pt (max rel. error {info['torchscript_max_rel_error']:.2g})"
          + (f", depth.onnx (onnxruntime max rel. error {err:.2g})" if err is not None else
             (", depth.onnx (unchecked: no onnxruntime)" if "onnx" in info else "")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
