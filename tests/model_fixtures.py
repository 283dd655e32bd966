"""Tiny checkpoints and datasets for the predict / export / packaging tests."""
from __future__ import annotations

from pathlib import Path

import torch

from articu_ops.rig import load_rig
from train.checkpoint import save_checkpoint
from train.config import Config
from train.nets import SurroundModel


def write_checkpoint(out: Path, rig_name: str = "articulated_10cam", height: int = 32, width: int = 64,
                     with_rig: bool = True, seed: int = 0, config_rig: str = None) -> Path:
    """An untrained model's checkpoint, as train.train writes it (random weights, seeded).
    ``config_rig``: the ``data.rig`` recorded (a dataset factory's rig need not be it)."""
    cfg = Config()
    cfg.data.rig, cfg.data.height, cfg.data.width = config_rig or rig_name, height, width
    rig = load_rig(rig_name)
    torch.manual_seed(seed)
    model = SurroundModel(rig, cfg.model, cfg.objective.taus)
    opt = torch.optim.Adam(model.parameters())
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    return save_checkpoint(Path(out), model, opt, sched, 0, cfg, keep_step_file=False, rig=rig if with_rig else None)


def generate(out: Path, frames: int = 3, sequences: int = 1, height: int = 24, width: int = 40, rig: str = "articulated_10cam",
             speed: float = 5.0) -> Path:
    from train.data import generate as gen
    rc = gen.main(["--out", str(out), "--sequences", str(sequences), "--frames", str(frames), "--height", str(height),
                   "--width", str(width), "--rig", rig, "--movers", "0", "--lidar-azimuth-steps", "64",
                   "--speed", str(speed), "--quiet", "--threads", "2"])
    assert rc in (0, None)
    return Path(out)


REPO = Path(__file__).resolve().parent.parent


def cmake_env():
    """CMake adds ccache itself: drop the ccache masquerade from PATH; paths relative to the repo
    so that every checkout hits the same cache entries (as scripts/cpp_tests.sh)."""
    import os
    env = dict(os.environ)
    env["PATH"] = ":".join(p for p in env.get("PATH", "").split(":") if p != "/usr/lib/ccache")
    env.setdefault("CCACHE_BASEDIR", str(REPO))
    env.setdefault("CCACHE_NOHASHDIR", "1")
    env.setdefault("CCACHE_SLOPPINESS", "include_file_mtime,include_file_ctime,time_macros")
    return env


_PREFIX = []


def installed_cmake_package() -> Path:
    """The C++ library of the top-level CMakeLists.txt installed into build/cmake-install: the
    prefix that find_package(articu_ops) uses. Built in build/cmake, configured exactly as
    scripts/cpp_tests.sh does, so that the C++ test run afterwards reuses the library (one build)."""
    import os
    import shutil
    import subprocess
    import sys
    if _PREFIX:
        return _PREFIX[0]
    if shutil.which("cmake") is None:
        import pytest
        pytest.skip("cmake is not installed (scripts/setup.sh installs it)")
    build = REPO / os.environ.get("BUILD_DIR", "build/cmake")
    prefix = REPO / "build" / "cmake-install"
    env = cmake_env()
    cmd = ["cmake", "-S", str(REPO), "-B", str(build), "-DARTICU_BUILD_TESTS=ON"]
    if shutil.which("ninja") and (not (build / "CMakeCache.txt").exists() or (build / "build.ninja").exists()):
        cmd += ["-G", "Ninja"]
    cuda = os.environ.get("ARTICU_WITH_CUDA", "")
    if cuda:
        cmd.append(f"-DARTICU_WITH_CUDA={'ON' if cuda.upper() in ('1', 'ON', 'TRUE') else 'OFF'}")
    cmd.append(f"-DARTICU_PYTHON={os.environ.get('ARTICU_PYTHON', sys.executable)}")
    for c in (cmd, ["cmake", "--build", str(build), "--target", "articu_ops", "-j", os.environ.get("JOBS", "2")],
              ["cmake", "--install", str(build), "--prefix", str(prefix)]):
        r = subprocess.run(c, env=env, capture_output=True, text=True, cwd=REPO)
        assert r.returncode == 0, f"{' '.join(c)} failed:\n{r.stdout[-4000:]}\n{r.stderr[-4000:]}"
    _PREFIX.append(prefix)
    return prefix


def torch_cmake_prefix() -> str:
    import torch.utils
    return torch.utils.cmake_prefix_path


def opencv_dev_installed() -> bool:
    import glob
    return bool(glob.glob("/usr/lib/*/cmake/opencv4/OpenCVConfig.cmake") + glob.glob("/usr/lib/cmake/opencv4/OpenCVConfig.cmake")
                + glob.glob("/usr/local/lib/cmake/opencv4/OpenCVConfig.cmake"))
