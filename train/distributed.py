"""Process group of a training run: torchrun's environment, gloo on CPU, NCCL on GPUs."""
from __future__ import annotations

import os

import torch
import torch.distributed as dist
from torch import Tensor


class Dist:
    def __init__(self, rank=0, world=1, local_rank=0, device=torch.device("cpu")):
        self.rank, self.world, self.local_rank, self.device = rank, world, local_rank, device

    @property
    def main(self) -> bool:
        return self.rank == 0

    def mean(self, x: Tensor) -> Tensor:
        if self.world == 1:
            return x
        x = x.detach().clone()
        dist.all_reduce(x)
        return x / self.world


def setup_distributed(device: str = "auto") -> Dist:
    """Reads torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK); initialises the group once."""
    want_cuda = torch.cuda.is_available() if device == "auto" else device == "cuda"
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("train.device=cuda but no CUDA device is visible")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    dev = torch.device("cuda", local) if want_cuda else torch.device("cpu")
    if want_cuda:
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if want_cuda else "gloo")
    return Dist(rank, world, local, dev)
