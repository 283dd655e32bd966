"""Loads the compiled extension and fails early, with the fix, when it does not match torch."""
import importlib

import torch

_REBUILD_HINT = (
    "Rebuild the extension for this torch: `bash scripts/setup.sh` "
    "(or `pip install --no-build-isolation -e .` inside your environment)."
)


def _torch_release(version: str) -> str:
    return version.split("+", 1)[0]


def load_library() -> None:
    try:
        importlib.import_module("articu_ops._C")
    except ImportError as err:  # missing build, or built against another libtorch
        raise ImportError(f"articu_ops: cannot load the compiled extension ({err}). {_REBUILD_HINT}") from err
    info = dict(item.split("=", 1) for item in torch.ops.articu._build_info().split(";"))
    running = _torch_release(torch.__version__)
    if info["torch"] != running:
        raise ImportError(
            f"articu_ops was built against torch {info['torch']} but torch {running} is running. {_REBUILD_HINT}"
        )
    if info["cuda"] != "none" and torch.version.cuda is not None and info["cuda"] != torch.version.cuda:
        raise ImportError(
            f"articu_ops was built with CUDA {info['cuda']} but torch uses CUDA {torch.version.cuda}. {_REBUILD_HINT}"
        )
