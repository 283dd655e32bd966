"""Small tensors made from host data (rig geometry, index lists), kept per device.

``torch.tensor(data, device="cuda")`` copies from pageable host memory and waits for the
device; a training step that builds its constants that way synchronises every time. Here each
one is made once per (owner, name, dtype, device) on an accelerator and reused; on the CPU a
fresh tensor is returned (nothing to wait for). Callers must not modify the result in place.
"""
import weakref
from typing import Any

import torch

_CACHE: "weakref.WeakKeyDictionary[Any, dict]" = weakref.WeakKeyDictionary()


def constant(owner: Any, name: str, values: Any, dtype: torch.dtype, device=None) -> torch.Tensor:
    """``torch.tensor(values, dtype=dtype, device=device)``, made once per ``owner`` (weakly
    referenced, hashable), ``name``, dtype and device when the device is not the CPU."""
    device = torch.device("cpu") if device is None else torch.device(device)
    if device.type == "cpu":
        return torch.tensor(values, dtype=dtype, device=device)
    per = _CACHE.setdefault(owner, {})
    key = (name, dtype, str(device))
    if key not in per:
        per[key] = torch.tensor(values, dtype=dtype, device=device)
    return per[key]
