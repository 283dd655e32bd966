"""Style: the C++/CUDA sources follow .clang-format (clang-format --dry-run --Werror over csrc/ and
tests/cpp/); the Python tree passes ruff with the settings of pyproject.toml."""
import sys
import pathlib
import re
import shutil
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
# The tree is formatted with this major version; others break some lines differently.
MAJOR = 14


def _clang_format():
    for name in (f"clang-format-{MAJOR}", "clang-format"):
        path = shutil.which(name)
        if path is None:
            continue
        out = subprocess.run([path, "--version"], capture_output=True, text=True, check=False).stdout
        match = re.search(r"version (\d+)\.", out)
        if match and int(match.group(1)) == MAJOR:
            return path
    return None


def _sources():
    return sorted(p for d in ("csrc", "tests/cpp") for p in (ROOT / d).rglob("*")
                  if p.suffix in (".h", ".cpp", ".cu", ".cuh"))


def test_sources_are_clang_formatted():
    exe = _clang_format()
    if exe is None:
        pytest.skip(f"clang-format {MAJOR} not found (Debian package clang-format-{MAJOR}); style not checked")
    files = _sources()
    assert len(files) > 20, "csrc/ and tests/cpp/ sources not found"
    proc = subprocess.run([exe, "--dry-run", "--Werror", f"--style=file:{ROOT / '.clang-format'}",
                           *map(str, files)], capture_output=True, text=True, check=False, cwd=ROOT)
    assert proc.returncode == 0, ("clang-format --dry-run --Werror found unformatted lines; run "
                                  f"'clang-format -i' on them:\n{proc.stderr[-4000:]}")


def test_python_tree_passes_ruff():
    proc = subprocess.run([sys.executable, "-m", "ruff", "--version"], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        pytest.skip("ruff is not installed (requirements.txt); Python style not checked")
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "."], capture_output=True, text=True,
                          check=False, cwd=ROOT)
    assert proc.returncode == 0, f"ruff check (pyproject.toml [tool.ruff]) found problems:\n{proc.stdout[-4000:]}"
