"""Fault injection (CPU): SIGKILL of the dataset generator, the trainer (also in the middle of a
checkpoint write) and the predictor at seeded random write points (tests/fault_harness.py);
the same command run again completes, and its outputs equal an uninterrupted run's."""
import json
import os
import random
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from fault_harness import counting
from train.data.generate import main as generate_main

ROOT = Path(__file__).resolve().parent.parent
GEN_ARGS = ["--sequences", "2", "--frames", "3", "--height", "16", "--width", "24", "--lidar-azimuth-steps", "64",
            "--movers", "1", "--quiet", "--threads", "1"]
TRAIN_ARGS = ["--dataset-factory", "train_fixtures:make_dataset", "--set", "data.height=16", "--set", "data.width=24",
              "--set", "train.threads=1", "--set", "train.image_every=0", "--set", "train.log_every=100",
              "--set", "train.max_steps=3", "--set", "train.ckpt_every=2"]
SAMPLES = "3"


def _harness(kill_at: int, mode: str, module: str, args):
    env = dict(os.environ, PYTHONPATH=f"{ROOT}:{ROOT / 'tests'}", OMP_NUM_THREADS="1", ARTICU_FAKE_SAMPLES=SAMPLES)
    return subprocess.run([sys.executable, "-W", "ignore", str(ROOT / "tests" / "fault_harness.py"), str(kill_at), mode,
                           module] + list(args), cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


def _tree(root: Path, skip=()):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and not any(str(p.relative_to(root)).startswith(s) for s in skip)}


# ---------------------------------------------------------------- generate

@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen") / "reference"
    with counting() as sw:
        assert generate_main(["--out", str(out)] + GEN_ARGS) == 0
    return out, sw.count


@pytest.mark.parametrize("draw", range(3))
def test_generate_killed_at_a_random_write_reruns_to_identical_files(tmp_path, generated, draw):
    ref, n_writes = generated
    rng = random.Random(20 + draw)
    kill_at, mode = rng.randint(1, n_writes), rng.choice(["before", "partial"])
    out = tmp_path / "ds"
    r = _harness(kill_at, mode, "train.data.generate", ["--out", str(out)] + GEN_ARGS)
    assert r.returncode == -9, (kill_at, mode, r.returncode, r.stderr[-2000:])
    assert generate_main(["--out", str(out)] + GEN_ARGS) == 0
    assert _tree(out) == _tree(ref), (kill_at, mode)


# ---------------------------------------------------------------- train

def _train_main(argv):
    from train.train import main
    old = os.environ.get("ARTICU_FAKE_SAMPLES")
    os.environ["ARTICU_FAKE_SAMPLES"] = SAMPLES
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            main(argv)
    finally:
        if old is None:
            os.environ.pop("ARTICU_FAKE_SAMPLES")
        else:
            os.environ["ARTICU_FAKE_SAMPLES"] = old


def _same_run(a: Path, b: Path):
    """Equal metrics, config (but the folder) and checkpoint files (names, and every tensor of their states)."""
    assert (a / "metrics.jsonl").read_text() == (b / "metrics.jsonl").read_text()
    ca, cb = (json.loads((x / "config.json").read_text()) for x in (a, b))
    ca["train"].pop("out"), cb["train"].pop("out")
    assert ca == cb
    names = sorted(p.name for p in (a / "checkpoints").iterdir())
    assert names == sorted(p.name for p in (b / "checkpoints").iterdir())
    assert not [p for p in list(b.iterdir()) + list((b / "checkpoints").iterdir()) if ".tmp" in p.name]
    for n in names:
        sa = torch.load(a / "checkpoints" / n, weights_only=False)
        sb = torch.load(b / "checkpoints" / n, weights_only=False)
        assert sa["step"] == sb["step"]
        for k, v in sa["model"].items():
            assert torch.equal(v, sb["model"][k]), (n, k)
        for pa, pb in zip(sa["optimizer"]["state"].values(), sb["optimizer"]["state"].values()):
            for k in pa:
                assert torch.equal(pa[k], pb[k]), (n, k)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "reference"
    with counting() as sw:
        _train_main(["--out", str(out)] + TRAIN_ARGS)
    return out, sw.count, sw.kinds.get("torch.save", 0)


def _rerun(out: Path):
    # What a user does after a crash: the same command, continued if the folder holds a run.
    _train_main(["--out", str(out)] + TRAIN_ARGS + (["--resume"] if (out / "config.json").exists() else []))


def test_train_killed_at_a_random_write_resumes_to_the_same_run(tmp_path, trained):
    ref, n_writes, _ = trained
    rng = random.Random(7)
    kill_at, mode = rng.randint(1, n_writes), rng.choice(["before", "partial"])
    out = tmp_path / "run"
    r = _harness(kill_at, mode, "train.train", ["--out", str(out)] + TRAIN_ARGS)
    assert r.returncode == -9, (kill_at, mode, r.returncode, r.stderr[-2000:])
    _rerun(out)
    _same_run(ref, out)


def test_train_killed_during_a_checkpoint_write_resumes_to_the_same_run(tmp_path, trained):
    ref, _, n_saves = trained
    assert n_saves >= 2
    kill_at = random.Random(11).randint(1, n_saves)
    out = tmp_path / "run"
    r = _harness(kill_at, "partial:torch.save", "train.train", ["--out", str(out)] + TRAIN_ARGS)
    assert r.returncode == -9, (kill_at, r.returncode, r.stderr[-2000:])
    torn = [p for p in (out / "checkpoints").iterdir() if ".tmp" in p.name]
    assert torn, "the kill should leave a torn temporary checkpoint"
    _rerun(out)
    _same_run(ref, out)


# ---------------------------------------------------------------- predict

@pytest.mark.skipif(not (ROOT / "train" / "predict.py").exists(), reason="train/predict.py does not exist yet")
def test_predict_killed_at_a_random_write_reruns_to_identical_files(tmp_path, trained, generated):
    ckpt, data = trained[0] / "checkpoints" / "last.pt", generated[0]
    args = ["--checkpoint", str(ckpt), "--input", str(data), "--device", "cpu", "--quiet"]
    from train.predict import main as predict_main
    ref = tmp_path / "reference"
    with counting() as sw:
        assert predict_main(args + ["--out", str(ref)]) in (0, None)
    kill_at = random.Random(3).randint(1, sw.count)
    out = tmp_path / "out"
    r = _harness(kill_at, "partial", "train.predict", args + ["--out", str(out)])
    assert r.returncode == -9, (kill_at, r.returncode, r.stderr[-2000:])
    assert predict_main(args + ["--out", str(out)]) in (0, None)
    assert _tree(out) == _tree(ref)
