"""Registers, spills and the occupancy they allow, per CUDA kernel, from ptxas (no GPU needed):

    python -m benchmarks.kernel_registers [--arch 90] [--tree DIR] [FILE.cu ...]   # default: DIR/csrc/cuda/*.cu

Each file is compiled as the extension compiles it (its include paths and defines, -O3,
``-Xptxas -v``) for one architecture. Per kernel instantiation: registers per thread, spill
stores / loads, static shared memory, and the blocks of 256 threads per SM that the register
file allows (65536 registers, allocated per warp in units of 256), i.e. the ceiling that
registers put on occupancy before shared memory and the launch are counted. Dynamic shared
memory is not in ptxas' report: the table cannot see that limit.
"""
import argparse
import glob
import os
import re
import subprocess
import sys
import sysconfig
from typing import List

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REGS_PER_SM, WARPS_PER_SM, ALLOC_UNIT, THREADS = 65536, 64, 256, 256
# Enumerators of the kernels' enum template arguments, in declaration order (c++filt prints numbers).
ENUMS = {"Members": ("all members", "members against the target", "MVRC members")}   # consistency::Members


def nvcc() -> str:
    from torch.utils.cpp_extension import CUDA_HOME   # the toolkit setup.py builds with

    path = os.path.join(CUDA_HOME or "", "bin", "nvcc")
    if not CUDA_HOME or not os.path.exists(path):
        raise SystemExit(f"no nvcc (CUDA_HOME={CUDA_HOME}): set CUDA_HOME")
    return path


def compile_flags(arch: str, tree: str = ROOT) -> List[str]:
    import torch.utils.cpp_extension as ext

    inc = [os.path.join(tree, "csrc", "include"), os.path.join(tree, "csrc"), *ext.include_paths(),
           sysconfig.get_paths()["include"], "/usr/include/eigen3"]
    return [f"-I{p}" for p in inc] + [
        "-D__CUDA_NO_HALF_OPERATORS__", "-D__CUDA_NO_HALF_CONVERSIONS__", "-D__CUDA_NO_BFLOAT16_CONVERSIONS__",
        "-D__CUDA_NO_HALF2_OPERATORS__", "--expt-relaxed-constexpr", "-O3", "-std=c++17", "-DARTICU_WITH_CUDA",
        "-DTORCH_API_INCLUDE_EXTENSION_H", "-DTORCH_EXTENSION_NAME=_C", f"-gencode=arch=compute_{arch},code=sm_{arch}",
        "-Xptxas", "-v"]


def blocks_by_registers(regs: int, threads: int = THREADS) -> int:
    per_warp = -(-regs * 32 // ALLOC_UNIT) * ALLOC_UNIT
    warps = (REGS_PER_SM // per_warp) if per_warp else WARPS_PER_SM
    return min(warps, WARPS_PER_SM) // (threads // 32)


def demangle(names: List[str]) -> List[str]:
    """Itanium-mangled names -> C++ signatures (c++filt, binutils: where nvcc's host compiler is)."""
    out = subprocess.run(["c++filt"], input="\n".join(names), capture_output=True, text=True, check=True)
    return out.stdout.splitlines()


def template_args(signature: str) -> List[str]:
    """The template arguments of a demangled kernel `ns::name<a, b<c>, (E)1>(params)`, namespaces dropped;
    an enumerator `(ns::Enum)k` of an enum in ENUMS as its name."""
    start = signature.find("<")
    args, depth, cur = [], 0, ""
    for ch in signature[start + 1:] if start >= 0 else "":
        if ch == ">" and depth == 0:
            args.append(cur)
            break
        if ch == "," and depth == 0:
            args.append(cur)
            cur = ""
            continue
        depth += (ch == "<") - (ch == ">")
        cur += ch
    out = []
    for a in (x.strip() for x in args):
        m = re.fullmatch(r"\((?:[\w:]+::)?(\w+)\)(-?\d+)", a)
        if m:
            names = ENUMS.get(m.group(1))
            out.append(names[int(m.group(2))] if names else f"{m.group(1)} {m.group(2)}")
        else:   # c10::Half -> half, as the dtype is named elsewhere
            name = re.sub(r"\w+::|\(anonymous namespace\)::", "", a)
            out.append(name.lower() if a.startswith("c10::") else name)
    return out


def parse(ptxas_log: str) -> List[dict]:
    """ptxas -v output -> one row per compiled entry function."""
    rows, cur = [], None
    lines = ptxas_log.splitlines()
    entries = [m.group(1) for m in (re.search(r"Compiling entry function '(\S+)'", x) for x in lines) if m]
    signatures = dict(zip(entries, demangle(entries))) if entries else {}
    for line in lines:
        m = re.search(r"Compiling entry function '(\S+)'", line)
        if m:
            sig = signatures[m.group(1)]
            k = re.search(r"(\w+_kernel)<", sig)
            args = template_args(sig)
            cur = {"kernel": k.group(1) if k else m.group(1), "dtype": args[0] if args else "?",
                   "template": ", ".join(args[1:]), "spill_stores": 0, "spill_loads": 0, "smem": 0}
            continue
        if cur is None:
            continue
        m = re.search(r"(\d+) bytes spill stores, (\d+) bytes spill loads", line)
        if m:
            cur["spill_stores"], cur["spill_loads"] = int(m.group(1)), int(m.group(2))
        m = re.search(r"Used (\d+) registers", line)
        if m:
            cur["registers"] = int(m.group(1))
            s = re.search(r"(\d+) bytes smem", line)
            cur["smem"] = int(s.group(1)) if s else 0
            cur["blocks_per_sm"] = blocks_by_registers(cur["registers"])
            cur["occupancy"] = cur["blocks_per_sm"] * THREADS / 32 / WARPS_PER_SM
            rows.append(cur)
            cur = None
    return rows


def measure(files: List[str], arch: str, tree: str = ROOT) -> List[dict]:
    """Compiles each file of `tree` (a source tree: this one, or e.g. a `git archive` of another commit)."""
    rows = []
    flags = compile_flags(arch, tree)
    for f in files:
        out = subprocess.run([nvcc(), *flags, "-c", f, "-o", os.devnull], capture_output=True, text=True, cwd=tree)
        if out.returncode:
            raise SystemExit(f"nvcc failed on {f}:\n{out.stderr[-3000:]}")
        for r in parse(out.stderr):
            r["file"] = os.path.relpath(os.path.join(tree, f), tree)
            rows.append(r)
    return rows


def markdown(rows: List[dict], arch: str) -> str:
    lines = [f"ptxas for sm_{arch}; blocks of {THREADS} threads per SM allowed by the register file "
             f"({REGS_PER_SM} registers, {WARPS_PER_SM} warps per SM).", "",
             "| file | kernel | dtype | other template arguments | registers | spill stores / loads (B) | static smem (B) "
             "| blocks/SM by registers | occupancy ceiling |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| `{r.get('file', '?')}` | `{r['kernel']}` | {r['dtype']} | {r.get('template', '')} | "
                     f"{r['registers']} | {r['spill_stores']} / "
                     f"{r['spill_loads']} | {r['smem']} | {r['blocks_per_sm']} | {r['occupancy']:.0%} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("files", nargs="*", help="CUDA sources relative to the tree (default: csrc/cuda/*.cu)")
    p.add_argument("--arch", default="90")
    p.add_argument("--tree", default=ROOT, help="the source tree to compile (default: this one)")
    a = p.parse_args(argv)
    tree = os.path.abspath(a.tree)
    files = a.files or sorted(os.path.relpath(f, tree) for f in glob.glob(os.path.join(tree, "csrc", "cuda", "*.cu")))
    sys.stdout.write(markdown(measure(files, a.arch, tree), a.arch))


if __name__ == "__main__":
    main()
