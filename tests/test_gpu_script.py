"""scripts/gpu.sh without a GPU: its syntax, every step's dry run, the time budget and what comes back."""
import os
import shutil
import subprocess
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "gpu.sh"
pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="no bash")


def script(*args, env=None, check=True):
    full = {**os.environ, **(env or {})}
    r = subprocess.run(["bash", str(SCRIPT), *args], cwd=ROOT, env=full, capture_output=True, text=True, timeout=60)
    if check:
        assert r.returncode == 0, r.stdout + r.stderr
    return r


def steps():
    return [line.split()[0] for line in script("list").stdout.splitlines() if line and not line[0].isspace()]


def test_syntax():
    r = subprocess.run(["bash", "-n", str(SCRIPT)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_every_step_dry_runs_from_a_bare_machine(tmp_path):
    names = steps()
    assert {"setup", "build", "test", "sanitize", "bench", "train-bench", "ablations", "scaling", "train"} <= set(names)
    # A python that does not exist: a dry run executes nothing.
    env = {"GPU_DRY_RUN": "1", "PY": str(tmp_path / "no-python"), "OUT": str(tmp_path / "out"),
           "GPU_RES": str(tmp_path / "res")}
    for name in names:
        out = script(name, env=env).stdout
        assert f"== {name} " in out and "every step passed" in out, out
        if name != "setup":   # every other step builds first when the extension is stale
            assert "setup.py build_ext --inplace" in out, out
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["gpu-logs.tgz", "summary.txt"]


def test_unknown_step_runs_nothing(tmp_path):
    r = script("test", "no-such-step", env={"GPU_DRY_RUN": "1", "OUT": str(tmp_path / "out"),
                                           "GPU_RES": str(tmp_path / "res")}, check=False)
    assert r.returncode == 2
    assert "unknown step 'no-such-step'" in r.stdout and "== test" not in r.stdout


def test_knobs_reach_the_commands(tmp_path):
    env = {"GPU_DRY_RUN": "1", "OUT": str(tmp_path / "out"), "GPU_RES": str(tmp_path / "res"),
           "BENCH_OPS": "smoothness,normal_terms", "SANITIZE": "memcheck", "PYTEST_K": "",
           "TRAIN_MODES": "amp", "ABL_JOBS": "5", "BUDGET": "215"}
    out = script("test", "sanitize", "bench", "train-bench", "ablations", env=env).stdout
    assert "--ops smoothness,normal_terms" in out
    assert "--tool memcheck" in out and "racecheck" not in out
    assert "pytest -q -p no:cacheprovider tests\n" in out             # empty PYTEST_K: every test
    assert "--amp" in out and "train_step-fp32" not in out
    assert "--jobs 5" in out and "--budget-minutes 3.1" in out         # (215 - 25) s of the budget


def _source(tmp_path, body):
    """Runs bash lines with the script's functions loaded, outside a dry run."""
    res, out = tmp_path / "res", tmp_path / "out"
    script = f'source "{SCRIPT}"; DRY=; RES="{res}"; OUT="{out}"; mkdir -p "$RES" "$OUT"\n' + body
    r = subprocess.run(["bash", "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=60)
    return r, res, out


def test_run_keeps_to_the_budget(tmp_path):
    r, res, _ = _source(tmp_path, 'run 5 "$RES/ok.log" echo hello; echo "rc=$?"\n'
                                  'run 1 "$RES/slow.log" sleep 5; echo "rc=$?"\n'
                                  'BUDGET=$((SECONDS + 10)); run 5 "$RES/late.log" echo no; echo "rc=$?"\n')
    lines = r.stdout.splitlines()
    assert (res / "ok.log").read_text() == "hello\n"
    assert lines[1] == "rc=0" and "timed out" in lines[2] and lines[3] == "rc=124"
    assert "SKIPPED (budget" in lines[4] and lines[5] == "rc=124" and not (res / "late.log").exists()


def test_what_comes_back(tmp_path):
    r, res, out = _source(tmp_path, """
        for f in a.md b.json c.md m.pt tb/events inductor-cache/k.py; do mkdir -p "$(dirname "$RES/$f")"; echo "$f" > "$RES/$f"; done
        GPU_KEEP=2
        keep "$RES/a.md" a-dev.md ops; keep "$RES/b.json" b-dev.json training; keep "$RES/c.md" c-dev.md ops
        keep "$RES/gone.md" gone-dev.md ops; : > "$RES/empty.md"; keep "$RES/empty.md" empty-dev.md ops
        echo "the call's output" > "$RES/summary.txt"
        finish
    """)
    assert r.returncode == 0, r.stdout + r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["a-dev.md", "b-dev.json", "gpu-logs.tgz", "summary.txt"]
    summary = (out / "summary.txt").read_text()
    assert "missing or empty: " in r.stdout and "empty.md" in r.stdout
    assert "in gpu-logs.tgz only: " in summary and "c-dev.md" in summary
    with tarfile.open(out / "gpu-logs.tgz") as t:
        members = {m.name for m in t.getmembers() if m.isfile()}
    assert members == {"res/a.md", "res/b.json", "res/c.md", "res/empty.md", "res/summary.txt"}   # no checkpoints, caches, TensorBoard


def test_ncu_limits_reads_the_details_page():
    """benchmarks.ncu_limits: the rows of ncu's details CSV per kernel, stall reasons ranked."""
    from benchmarks import ncu_limits
    head = '"ID","Kernel Name","Section Name","Metric Name","Metric Unit","Metric Value"'
    kern = '"3","void ns::photometric_backward_kernel<float>(Data<T1>, Plan)"'
    text = "\n".join(["==PROF== Connected", head,
                      f'{kern},"Occupancy","Achieved Occupancy","%","31.5"',
                      f'{kern},"Occupancy","Registers Per Thread","register/thread","168"',
                      f'{kern},"Command line profiler metrics","{ncu_limits.STALL_METRICS[0]}","","1,204.5"',
                      f'{kern},"Command line profiler metrics","{ncu_limits.STALL_METRICS[3]}","","9.5"',
                      f'{kern},"Command line profiler metrics","{ncu_limits.STALL_METRICS[1]}","","0"'])
    kernels = ncu_limits.read(text)
    assert list(kernels) == ["3: ns::photometric_backward_kernel<float>"]
    md = ncu_limits.report(kernels)
    assert "| Registers Per Thread | 168 register/thread |" in md
    lines = [line for line in md.splitlines() if line.startswith("| long_scoreboard") or line.startswith("| barrier")]
    assert lines == ["| long_scoreboard | 1204.50 | 99% |", "| barrier | 9.50 | 1% |"]   # ranked; zero rows dropped
    assert "short_scoreboard" not in md


def test_kernel_registers_reads_ptxas_and_counts_blocks():
    from benchmarks import kernel_registers as kr

    log = """ptxas info    : Compiling entry function '_ZN6articu12_GLOBAL__N_127photometric_backward_kernelIfEEvNS_4DataIT_EE' for 'sm_90'
ptxas info    : Function properties for _ZN6articu12_GLOBAL__N_127photometric_backward_kernelIfEEvNS_4DataIT_EE
    16 bytes stack frame, 12 bytes spill stores, 16 bytes spill loads
ptxas info    : Used 80 registers, used 1 barriers, 384 bytes smem, 400 bytes cmem[0]
ptxas info    : Compiling entry function '_ZN6articu12_GLOBAL__N_126consistency_forward_kernelIdEEvNS_4DataIT_EE' for 'sm_90'
ptxas info    : Function properties for _ZN6articu12_GLOBAL__N_126consistency_forward_kernelIdEEvNS_4DataIT_EE
    0 bytes stack frame, 0 bytes spill stores, 0 bytes spill loads
ptxas info    : Used 218 registers, used 0 barriers, 400 bytes cmem[0]
"""
    rows = kr.parse(log)
    assert [(r["kernel"], r["dtype"], r["registers"], r["spill_stores"], r["spill_loads"], r["smem"]) for r in rows] == [
        ("photometric_backward_kernel", "float", 80, 12, 16, 384), ("consistency_forward_kernel", "double", 218, 0, 0, 0)]
    # 80 registers: 2560 a warp, 25 warps of 64, 3 blocks of 8 warps; 218: 7168 a warp, 9 warps, 1 block.
    assert [r["blocks_per_sm"] for r in rows] == [3, 1]
    assert kr.blocks_by_registers(121) == 2 and kr.blocks_by_registers(64) == 4 and kr.blocks_by_registers(32) == 8
    assert "| 3 | 38% |" in kr.markdown(rows, "90")
    # Template arguments from the demangled name: types without namespaces, enumerators by name.
    sig = kr.demangle(["_ZN6articu12_GLOBAL__N_127consistency_backward_kernelIfLNS_11consistency7MembersE2ENS0_12"
                       "FloatScatterIfEEEEvNS2_4DataIT_EENS_7context4PlanEiPKS7_PKiT1_PS7_SG_SG_",
                       "_ZN6articu12_GLOBAL__N_132depth_to_normals_backward_kernelIN3c108BFloat16EfLb1EEEvPKT_"])
    assert kr.template_args(sig[0]) == ["float", "MVRC members", "FloatScatter<float>"]
    assert kr.template_args(sig[1]) == ["bfloat16", "float", "true"]
