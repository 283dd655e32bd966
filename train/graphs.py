"""The objective's forward and backward replayed from CUDA graphs (``train.cuda_graph``).

A training step calls the objective's ~100 kernels; at batch 1 their launch time, not their
work, bounds the step. :class:`GraphedObjective` captures the objective once with
:func:`torch.cuda.make_graphed_callables` and then replays one forward graph and one backward
graph per step. The networks stay eager (cuDNN picks its own algorithms per shape).
"""
from __future__ import annotations

import contextlib
from typing import Dict, Optional, Tuple

import torch
from torch import Tensor
from torch.utils._pytree import tree_flatten, tree_map


def _signature(args) -> Tuple:
    leaves, spec = tree_flatten(args)
    return str(spec), tuple((tuple(x.shape), x.dtype, x.device, x.requires_grad) for x in leaves)


@contextlib.contextmanager
def _thread_local_capture():
    """``make_graphed_callables`` captures in the "global" mode, where a CUDA call from any
    other thread breaks the capture; the DataLoader's pin-memory thread makes such calls
    (pinned allocations, event queries) while the first step is captured. It offers no
    switch, so its ``torch.cuda.graph`` is given "thread_local" for the capture: only the
    capturing thread is restricted, and the pin thread never touches the captured stream."""
    base = torch.cuda.graph

    class graph(base):
        def __init__(self, cuda_graph, *args, **kwargs):
            if len(args) < 3:   # (pool, stream, capture_error_mode) may come by position
                kwargs.setdefault("capture_error_mode", "thread_local")
            super().__init__(cuda_graph, *args, **kwargs)

    torch.cuda.graph = graph
    try:
        yield
    finally:
        torch.cuda.graph = base


class GraphedObjective:
    """``objective(batch, disp, depth, body_motion)`` with its forward and backward replayed from
    CUDA graphs captured at the first call.

    The first call fixes the batch's keys, every tensor's shape and dtype, and which inputs need
    a gradient; a later call that differs raises ``ValueError``. Later calls copy their inputs
    into the captured ones, replay, and return the captured outputs: the next call overwrites
    them, so read or copy them first (the training loop stacks the logged values at once). The
    objective must not synchronise with the host nor branch on tensor values (a training step
    runs under ``torch.cuda.set_sync_debug_mode("error")`` in the GPU tests). Attributes
    (``dropped``, ``weights``, ...) are the wrapped objective's.
    """

    def __init__(self, objective):
        self.objective = objective
        self._graphed = None
        self._signature: Optional[Tuple] = None

    def __getattr__(self, name):
        return getattr(self.objective, name)

    def _call(self, batch: Dict[str, Tensor], disp: Dict[int, Tensor], depth: Dict[int, Tensor], motion: Tensor):
        return self.objective(batch, disp, depth, motion)

    def __call__(self, batch: Dict[str, Tensor], disp: Dict[int, Tensor], depth: Dict[int, Tensor],
                 body_motion: Optional[Tensor]):
        if body_motion is None:
            raise ValueError("GraphedObjective: 'body_motion' must be a tensor (the graph's inputs are fixed)")
        args = ({k: v for k, v in batch.items() if torch.is_tensor(v)}, dict(disp), dict(depth), body_motion)
        sig = _signature(args)
        if self._graphed is None:
            leaves = tree_flatten(args)[0]
            if not all(x.is_cuda for x in leaves):
                raise ValueError("GraphedObjective: every input must be a CUDA tensor")
            # Captured on copies: the graph's inputs must not belong to the first step's autograd graph.
            sample = tree_map(lambda x: x.detach().clone().requires_grad_(x.requires_grad), args)
            with _thread_local_capture():
                self._graphed = torch.cuda.make_graphed_callables(self._call, sample, allow_unused_input=True)
            self._signature = sig
        elif sig != self._signature:
            raise ValueError("GraphedObjective: the inputs differ from those captured (keys, shapes, dtypes or "
                             "which need a gradient); a CUDA graph replays fixed shapes: keep the batch size "
                             "and resolution of a run fixed (drop_last batches)")
        return self._graphed(*args)


__all__ = ["GraphedObjective"]
