import json

import pytest
import torch

from benchmarks import ab_builds


@pytest.mark.parametrize("op", sorted(ab_builds.OPS))
@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs a CUDA device"))])
def test_two_builds_timed_and_compared(tmp_path, device, op):
    base = tmp_path / "base"
    ab_builds.snapshot(str(base))
    with pytest.raises(SystemExit, match="exists"):
        ab_builds.snapshot(str(base))
    res = ab_builds.main(["--a", str(base), "--size", "24x40", "--rounds", "1", "--reps", "1", "--label", "same",
                          "--device", device, "--op", op, "--out", str(tmp_path / "out")])
    # The same binary in both folders: the same bits, each process importing its own copy.
    assert [r["pass"] for r in res["rows"]] == ["forward", "forward+backward"]
    assert all(r["same"] and r["a_s"] > 0 and r["b_s"] > 0 for r in res["rows"])
    assert all(v == 0 for r in res["rows"] for v in r["max_rel_diff"].values())
    assert res["rows"][0]["mvrc"] > 0   # both workloads carry MVRC rows
    written = list((tmp_path / "out").glob(f"{ab_builds.OPS[op]}-*-ab-same.json"))
    assert len(written) == 1 and json.loads(written[0].read_text())["rows"][0]["groups"] == res["rows"][0]["groups"]
