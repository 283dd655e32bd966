"""train.experiments.scaling end to end on CPU (gloo): 1 and 2 processes, throughput from timing.json,
efficiency against the 1-process run, and the 2-process losses against one process on the
same global batch."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from train.experiments.scaling import max_rel_diff, throughput

ROOT = Path(__file__).resolve().parent.parent


def test_throughput_reads_timing_after_the_warmup(tmp_path):
    (tmp_path / "timing.json").write_text(json.dumps(
        {"world": 2, "batch_size": 3, "device_name": "cpu", "step_seconds": [9.0, 0.5, 1.5]}))
    r = throughput(tmp_path, warmup=1)
    assert r["timed_steps"] == 2 and r["s_per_step"] == 1.0
    assert r["samples_per_s"] == 2 * 3 * 2 / 2.0
    with pytest.raises(ValueError):
        throughput(tmp_path, warmup=3)
    assert max_rel_diff([1.0, 2.2], [1.0, 2.0]) == pytest.approx(0.1)


def test_two_gloo_processes_scale_and_agree(tmp_path):
    env = dict(os.environ, PYTHONPATH=f"{ROOT}:{ROOT / 'tests'}", ARTICU_FAKE_SAMPLES="2")
    cmd = [sys.executable, "-W", "ignore", "-m", "train.experiments.scaling", "--out", str(tmp_path), "--procs", "1,2",
           "--height", "24", "--width", "40", "--steps", "3", "--warmup", "1", "--agree-steps", "2", "--threads", "1",
           "--dataset-factory", "train_fixtures:make_dataset", "--set", "train.device=cpu"]
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads((tmp_path / "scaling.json").read_text())
    one, two = out["runs"]
    assert (one["world"], two["world"]) == (1, 2) and one["efficiency"] == 1.0
    assert two["samples_per_s"] > 0 and two["timed_steps"] == 2
    assert two["efficiency"] == pytest.approx(two["samples_per_s"] / (2 * one["samples_per_s"]))
    a = out["agreement"]
    assert len(a["losses_ddp"]) == len(a["losses_single"]) == 2
    # As tests/test_train_ddp.py: step 1 to float rounding, later steps to 1e-3.
    assert a["step1_rel_diff"] <= 1e-5 and a["max_rel_diff"] <= 1e-3, a
    assert "| 2 | 1 | 2 |" in (tmp_path / "scaling.md").read_text()
