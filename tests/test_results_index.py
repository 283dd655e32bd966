"""benchmarks/results/README.md indexes every file under benchmarks/results, and nothing else.

The index's "## Files" section has one table row per result (a .md and its .json may share a
row); the first cell names the files, relative to benchmarks/results, in backticks.
"""
import re
import shutil
from pathlib import Path

import pytest

RESULTS = Path(__file__).resolve().parent.parent / "benchmarks" / "results"
TOPICS = ("ops", "training", "logs")
NAME = re.compile(r"[A-Za-z0-9_.-]+")   # what the device tool returns and shells take unquoted


def indexed(index_text: str) -> list:
    """The file names in the first cell of every table row of the "## Files" section."""
    if "\n## Files\n" not in index_text:
        raise AssertionError("benchmarks/results/README.md has no '## Files' section")
    section = index_text.split("\n## Files\n", 1)[1].split("\n## ", 1)[0]
    names = []
    for line in section.splitlines():
        if line.startswith("|") and not line.startswith("|---") and not line.startswith("| file |"):
            names += re.findall(r"`([^`]+)`", line.strip("|").split("|", 1)[0])
    return names


def index_problems(results: Path) -> list:
    """Everything that breaks the index's contract, one line each (empty: the index is right)."""
    names = indexed((results / "README.md").read_text())
    listed = set(names)
    present = {p.relative_to(results).as_posix() for p in results.rglob("*")
               if p.is_file() and p != results / "README.md"}
    problems = [f"not in the index: {f}" for f in sorted(present - listed)]
    problems += [f"indexed but missing: {f}" for f in sorted(listed - present)]
    problems += [f"indexed twice: {f}" for f in sorted({n for n in names if names.count(n) > 1})]
    for f in sorted(present):
        parts = f.split("/")
        if len(parts) != 2 or parts[0] not in TOPICS:
            problems.append(f"not in one of the topic folders {TOPICS}: {f}")
        elif not NAME.fullmatch(parts[1]):
            problems.append(f"name outside [A-Za-z0-9_.-]: {f}")
    return problems


def test_every_result_file_is_indexed_and_every_indexed_file_exists():
    problems = index_problems(RESULTS)
    assert not problems, ("benchmarks/results/README.md and the folder disagree (add or fix its rows):\n"
                          + "\n".join(problems))


def test_index_check_catches_a_missing_row_and_a_dangling_row(tmp_path):
    copy = tmp_path / "results"
    shutil.copytree(RESULTS, copy)
    assert index_problems(copy) == []
    (copy / "ops" / "smoothness-cpu-test-2threads.md").write_text("new result\n")
    text = (copy / "README.md").read_text()
    row = "| `training/gone-cpu-test.md` | nothing | cpu | 0000000 | none |\n"
    (copy / "README.md").write_text(text.replace("\n### training/\n", "\n### training/\n\n" + row, 1))
    (copy / "stray.txt").write_text("outside the topic folders\n")
    assert index_problems(copy) == [
        "not in the index: ops/smoothness-cpu-test-2threads.md",
        "not in the index: stray.txt",
        "indexed but missing: training/gone-cpu-test.md",
        "not in one of the topic folders ('ops', 'training', 'logs'): stray.txt",
    ]


def test_harness_names_follow_the_scheme():
    from benchmarks import harness
    stem = harness.result_stem("out", "smoothness-normal_terms", "cpu", "", "quick", threads=3)
    assert stem == f"out/smoothness-normal_terms-{harness.device_slug('cpu')}-3threads-quick"
    assert NAME.fullmatch(stem.split("/")[1])
    with pytest.raises(ValueError, match="only letters"):
        harness.result_stem("out", "smoothness,normal_terms", "cpu")
