"""Data-parallel training: 2 gloo processes with 1 rig each agree with one process on the
same global batch of 2 rigs (losses step for step, final weights).

GroupNorm networks (``model.norm=group``): batch-norm statistics are per process by design
(SyncBN needs a GPU), so the exact equality only holds for per-sample normalisation."""
import warnings

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from train.distributed import Dist
from train.train import train
from train_fixtures import cached_dataset, small_config

STEPS = 2


def _config(out, batch):
    return small_config(out, model__norm="group", train__batch_size=batch, train__max_steps=STEPS, train__threads=1,
                        train__ckpt_every=100)


def _worker(rank, world, init_file, out, result):
    warnings.simplefilter("ignore")
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        ds = cached_dataset(2, 24, 40, 0)
        h = train(_config(out, 1), ds, d=Dist(rank, world, rank, torch.device("cpu")), log=False)
        if rank == 0:
            torch.save(h, result)
    finally:
        dist.destroy_process_group()


def test_two_gloo_processes_match_one_process(tmp_path):
    torch.set_num_threads(1)
    ds = cached_dataset(2, 24, 40, 0)          # render once; the workers read the disk cache
    mp.spawn(_worker, args=(2, str(tmp_path / "init"), str(tmp_path / "ddp"), str(tmp_path / "h.pt")), nprocs=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        single = train(_config(tmp_path / "one", 2), ds, log=False)
    ddp = torch.load(tmp_path / "h.pt", weights_only=False)
    assert len(ddp) == len(single) == STEPS
    # Step 1 (same weights) agrees to float rounding; later steps may flip a pixel's discrete
    # min / auto-mask choice after rounding-level weight differences, hence 1e-3 there.
    for i, (a, b) in enumerate(zip(ddp, single)):
        assert a.keys() == b.keys()
        for k in a:
            assert abs(a[k] - b[k]) <= (1e-5 if i == 0 else 1e-3) * max(1.0, abs(b[k])), (i, k, a[k], b[k])
    w_ddp = torch.load(tmp_path / "ddp" / "checkpoints" / "last.pt", weights_only=False)["model"]
    w_one = torch.load(tmp_path / "one" / "checkpoints" / "last.pt", weights_only=False)["model"]
    off = total = 0
    for k, v in w_one.items():
        # Adam normalises the step: where a gradient is ~0, rounding-level differences of it
        # still move the weight by up to lr (1e-4) per step. So: nearly every weight equal to
        # 1e-6, and none off by more than the steps could move it.
        if not v.is_floating_point():
            assert torch.equal(w_ddp[k], v), k
            continue
        diff = (w_ddp[k] - v).abs()
        off += int((diff > 1e-6).sum())
        total += diff.numel()
        assert float(diff.max()) <= 2 * 1e-4 * STEPS, k
    assert off < 1e-3 * total, (off, total)
    # The runs did train (weights moved from the seed's initialisation).
    from train.nets import SurroundModel
    torch.manual_seed(0)
    init = SurroundModel(ds.rig, _config(tmp_path, 1).model, (-1, 1)).state_dict()
    moved = sum(int(not torch.equal(init[k], v)) for k, v in w_one.items() if v.is_floating_point())
    assert moved > 10
