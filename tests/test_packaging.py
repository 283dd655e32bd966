"""Packaging: the wheel and the editable install in clean virtual environments, the shipped rigs and
presets, the console scripts, and a CMake project that find_package()s the installed C++ library.

The builds reuse the torch already installed (``--no-build-isolation``: torch is a build requirement
of the extension and is gigabytes) and ccache; the extension is built without CUDA kernels here.
Deselect with ``-m "not packaging"`` for a quick local run.
"""
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from model_fixtures import REPO, cmake_env, installed_cmake_package, torch_cmake_prefix

pytestmark = pytest.mark.packaging

_ANYWHERE = shutil.ignore_patterns(".git", "*.so", "__pycache__", "*.egg-info", ".pytest_cache", ".hypothesis")
_TOP = {".venv", "build", "runs", "data", "dist", ".whl"}      # the checkout's own outputs (top level only)


def IGNORE(folder, names):
    top = _TOP & set(names) if Path(folder) == REPO else set()
    return top | set(_ANYWHERE(folder, names))


def run(cmd, cwd, env=None, timeout=900):
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{' '.join(map(str, cmd))} failed ({r.returncode}):\n{r.stdout[-4000:]}\n{r.stderr[-4000:]}"
    return r


def build_env(src: Path):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    env.update(ARTICU_WITH_CUDA="0", MAX_JOBS=env.get("MAX_JOBS", "2"), CCACHE_BASEDIR=str(src), CCACHE_NOHASHDIR="1",
               CCACHE_SLOPPINESS="include_file_mtime,include_file_ctime,time_macros")
    if Path("/usr/lib/ccache").is_dir():
        env["PATH"] = "/usr/lib/ccache:" + env.get("PATH", "")
    return env


def clean_venv(path: Path) -> Path:
    """A new venv that sees this environment's packages (torch, pip, ...) through a .pth file, but
    not this checkout (no PYTHONPATH, no source tree on its path)."""
    run([sys.executable, "-m", "venv", "--without-pip", path], cwd=path.parent)
    py = path / "bin" / "python"
    site = run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=path.parent).stdout.strip()
    Path(site, "_outer_env.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return py


def venv_env():
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return env


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    src = tmp_path_factory.mktemp("pkg") / "src"
    shutil.copytree(REPO, src, ignore=IGNORE)
    return src


@pytest.fixture(scope="module")
def wheel(source):
    dist = source.parent / "dist"
    run([sys.executable, "-m", "pip", "wheel", "--no-build-isolation", "--no-deps", "-q", "-w", dist, source], cwd=source,
        env=build_env(source))
    wheels = list(dist.glob("articu_ops-0.1.0-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


CHECKPOINT = """
import sys, torch
from pathlib import Path
from articu_ops.rig import load_rig
from train.config import Config
from train.nets import SurroundModel
from train.checkpoint import save_checkpoint
cfg = Config(); cfg.data.height, cfg.data.width = 32, 64
rig = load_rig("articulated_10cam")
m = SurroundModel(rig, cfg.model, cfg.objective.taus)
opt = torch.optim.Adam(m.parameters()); sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
save_checkpoint(Path(sys.argv[1]), m, opt, sched, 0, cfg, keep_step_file=False, rig=rig)
"""


def test_wheel_ships_rigs_presets_and_scripts_and_predicts_in_a_clean_venv(wheel, tmp_path):
    import zipfile
    names = zipfile.ZipFile(wheel).namelist()
    for f in ("articu_ops/rigs/articulated_10cam.json", "articu_ops/rigs/car_6cam.json", "train/configs/ddad.json",
              "train/configs/paper_synthetic.json", "train/predict.py", "train/data/loader.py"):
        assert f in names, f
    assert any(n.startswith("articu_ops/_C") and n.endswith(".so") for n in names)
    py = clean_venv(tmp_path / "venv")
    env = venv_env()
    run([py, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", wheel], cwd=tmp_path, env=env)
    bin_ = py.parent
    for script in ("articu-generate", "articu-train", "articu-evaluate", "articu-predict", "articu-export"):
        assert (bin_ / script).is_file(), script
    r = run([py, "-c", "import articu_ops, train.predict; from articu_ops.rig import RIG_DIR, load_rig; "
                       "print(articu_ops.__file__); print(RIG_DIR); print(load_rig('articulated_10cam').n_cams)"],
            cwd=tmp_path, env=env)
    where, rig_dir, n = r.stdout.split()
    assert where.startswith(str(tmp_path / "venv")) and rig_dir.startswith(str(tmp_path / "venv")) and n == "10"
    run([bin_ / "articu-generate", "--out", tmp_path / "ds", "--sequences", "1", "--frames", "2", "--height", "32",
         "--width", "64", "--movers", "0", "--lidar-azimuth-steps", "64", "--quiet"], cwd=tmp_path, env=env)
    run([py, "-c", CHECKPOINT, tmp_path / "run"], cwd=tmp_path, env=env)
    run([bin_ / "articu-predict", "--checkpoint", tmp_path / "run/checkpoints/last.pt", "--input", tmp_path / "ds",
         "--out", tmp_path / "pred", "--quiet", "--device", "cpu"], cwd=tmp_path, env=env)
    for k in ("000000", "000001"):
        assert (tmp_path / "pred" / "seq_0000" / k / "points.ply").is_file()
        assert (tmp_path / "pred" / "seq_0000" / k / "C9_depth.png").is_file()


def test_editable_install_in_a_clean_venv(wheel, source, tmp_path):
    py = clean_venv(tmp_path / "venv")
    env = venv_env()
    env.update({k: v for k, v in build_env(source).items() if k.startswith(("CCACHE", "ARTICU", "MAX_JOBS", "PATH"))})
    run([py, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "-e", source], cwd=tmp_path, env=env)
    r = run([py, "-c", "import articu_ops, torch; from articu_ops.rig import RIG_DIR, load_rig; print(articu_ops.__file__); "
                       "print(RIG_DIR); print(load_rig('car_6cam').n_cams); "
                       "print(float(articu_ops.depth_to_normals(torch.ones(1, 1, 4, 4), torch.eye(3)[None])[0, 2].mean()))"],
            cwd=tmp_path, env=venv_env())
    where, rig_dir, n, nz = r.stdout.split()
    assert where == str(source / "articu_ops" / "__init__.py") and rig_dir == str(source / "articu_ops" / "rigs")
    assert n == "6" and float(nz) == -1.0
    r = run([py.parent / "articu-predict", "--help"], cwd=tmp_path, env=venv_env())
    assert "--checkpoint" in r.stdout


def test_cmake_consumer_finds_the_installed_package(tmp_path):
    prefix = installed_cmake_package()
    assert (prefix / "lib" / "cmake" / "articu_ops" / "articu_opsConfig.cmake").is_file() or \
        list(prefix.glob("lib*/cmake/articu_ops/articu_opsConfig.cmake"))
    build = tmp_path / "build"
    env = cmake_env()
    run(["cmake", "-S", REPO / "examples" / "consumer", "-B", build, "-DCMAKE_BUILD_TYPE=Release",
         f"-DCMAKE_PREFIX_PATH={prefix};{torch_cmake_prefix()}"], cwd=tmp_path, env=env)
    run(["cmake", "--build", build, "-j", "2"], cwd=tmp_path, env=env)
    r = run([build / "consumer"], cwd=tmp_path)
    assert "reproject max error 0" in r.stdout and "valid 20/20" in r.stdout
