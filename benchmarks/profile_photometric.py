"""One forward + backward of the photometric op on the paper workload, for a profiler:

    ncu -k regex:photometric --metrics dram__bytes_read.sum,dram__bytes_write.sum,gpu__time_duration.sum \
        python -m benchmarks.profile_photometric

ncu's DRAM bytes and kernel time give the achieved bandwidth of each kernel (forward, backward).
``--pnc`` adds one forward + backward of the prior-normal consistency (normal_consistency on the
same context rows, benchmarks.geometric_consistency's pnc case).
"""
import sys

import torch

import articu_ops  # noqa: F401
from benchmarks.photometric_loss import paper_workload


def main():
    a = paper_workload(384, 640, "cuda")
    a["target_depth"].requires_grad_()
    a["src_T_tgt"].requires_grad_()
    loss = articu_ops.photometric_loss(*a.values())[0]
    torch.autograd.grad(loss.sum(), (a["target_depth"], a["src_T_tgt"]))
    if "--pnc" in sys.argv[1:]:
        from benchmarks.geometric_consistency import workload
        p = workload("pnc", 384, 640, "cuda")
        p["target_depth"].requires_grad_()
        p["src_T_tgt"].requires_grad_()
        loss = articu_ops.normal_consistency(**p)[0]
        torch.autograd.grad(loss.sum(), (p["target_depth"], p["src_T_tgt"]))
    torch.cuda.synchronize()


if __name__ == "__main__":
    main()
