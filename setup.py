"""Builds articu_ops._C with torch.utils.cpp_extension (ninja); the rest of the packaging is pyproject.toml.

    pip install --no-build-isolation .        (or -e . for a development install)

Environment switches (all optional):
  ARTICU_WITH_CUDA=0/1     force the CUDA kernels off/on (default: on when nvcc is found)
  TORCH_CUDA_ARCH_LIST     CUDA architectures (default "9.0", Hopper)
  ARTICU_DEBUG=1           -O0 -g
  NVCC_FLAGS               extra nvcc flags
  MAX_JOBS                 parallel compile jobs (torch's ninja setting)
  EIGEN3_INCLUDE_DIR       Eigen's headers (default: /usr/include/eigen3, Debian's libeigen3-dev)
"""
import os
import shutil
import sys
import sysconfig
from pathlib import Path

from setuptools import setup
from torch.utils.cpp_extension import BuildExtension, CppExtension, CUDAExtension, CUDA_HOME

ROOT = Path(__file__).resolve().parent


def read_sources():
    sections, current = {"cpu": [], "cuda": []}, None
    for line in (ROOT / "csrc" / "SOURCES").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            current = line.strip("[]")
        else:
            sections[current].append(line)
    return sections


def want_cuda():
    flag = os.environ.get("ARTICU_WITH_CUDA")
    if flag is not None:
        return flag == "1"
    return CUDA_HOME is not None and shutil.which(os.path.join(CUDA_HOME, "bin", "nvcc")) is not None


def extension():
    sources = read_sources()
    debug = os.environ.get("ARTICU_DEBUG") == "1"
    opt = ["-O0", "-g"] if debug else ["-O3"]
    cxx = opt + ["-std=c++17", "-fopenmp", "-DAT_PARALLEL_OPENMP"]
    # ICP uses Eigen and nanoflann (header-only; Debian libeigen3-dev, libnanoflann-dev).
    eigen = os.environ.get("EIGEN3_INCLUDE_DIR", "/usr/include/eigen3")
    if not os.path.exists(os.path.join(eigen, "Eigen", "Dense")):
        raise RuntimeError(f"Eigen headers not found in {eigen}: install libeigen3-dev or set EIGEN3_INCLUDE_DIR")
    include_dirs = [str(ROOT / "csrc" / "include"), str(ROOT / "csrc"), eigen]
    files = sources["cpu"] + ["csrc/python_module.cpp"]
    with_cuda = want_cuda()
    os.environ.setdefault("TORCH_CUDA_ARCH_LIST", "9.0")
    if with_cuda:
        nvcc = opt + ["-std=c++17", "--expt-relaxed-constexpr", "-lineinfo", "-DARTICU_WITH_CUDA"]
        nvcc += os.environ.get("NVCC_FLAGS", "").split()
        cxx.append("-DARTICU_WITH_CUDA")
        print(f"articu_ops: CUDA on, arch {os.environ['TORCH_CUDA_ARCH_LIST']}, nvcc flags {nvcc}")
        return CUDAExtension(
            "articu_ops._C",
            files + sources["cuda"],
            include_dirs=include_dirs,
            extra_compile_args={"cxx": cxx, "nvcc": nvcc},
            extra_link_args=["-fopenmp"],
        )
    print("articu_ops: CUDA off (no nvcc or ARTICU_WITH_CUDA=0)")
    return CppExtension(
        "articu_ops._C", files, include_dirs=include_dirs, extra_compile_args={"cxx": cxx},
        extra_link_args=["-fopenmp"],
    )


class ArticuBuildExt(BuildExtension.with_options(use_ninja=True)):
    """An editable install (``pip install -e .``) builds in a new temporary folder every time;
    keep its objects in the project's build/ as ``build_ext --inplace`` does, so ninja rebuilds
    only what changed."""

    def finalize_options(self):
        super().finalize_options()
        if getattr(self, "editable_mode", False):
            self.build_temp = str(ROOT / "build" / f"temp.{sysconfig.get_platform()}-{sys.implementation.cache_tag}")


# Metadata, packages, package data (the rigs, the presets) and console scripts: pyproject.toml.
setup(
    ext_modules=[extension()],
    cmdclass={"build_ext": ArticuBuildExt},
)
