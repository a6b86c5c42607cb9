"""The repository stands alone: CI fails on an empty suite, no citation of files it lacks, tests that cannot hide."""

from __future__ import annotations

import os
import re
import stat
import subprocess
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TEXT_SUFFIXES = {".py", ".md", ".sh", ".toml", ".yaml", ".yml", ".txt", ".cfg"}
SKIP_DIRS = {".git", ".ci/venv", ".venv", "venv", ".bench-venv", "build", "dist", ".pytest_cache", ".ruff_cache"}


def _text_files() -> list[Path]:
    files = []
    for path in ROOT.rglob("*"):
        relative = path.relative_to(ROOT).as_posix()
        if any(relative == d or relative.startswith(d + "/") for d in SKIP_DIRS) or "__pycache__" in relative:
            continue
        if path.is_file() and (path.suffix in TEXT_SUFFIXES or relative == ".ci/run") and path != Path(__file__):
            files.append(path)
    return files


def _fake_tools(bin_dir: Path, pytest_exit: int) -> None:
    """A python3 whose venv holds a python and a pip that succeed, except ``python -m pytest``."""
    bin_dir.mkdir()
    script = (
        "#!/usr/bin/env bash\n"
        'if [ "$1" = "-m" ] && [ "$2" = "venv" ]; then\n'
        '  mkdir -p "$3/bin"\n'
        f'  printf \'export PATH="%s:$PATH"\\n\' "$3/bin" > "$3/bin/activate"\n'
        f'  printf \'#!/usr/bin/env bash\\nif [ "$2" = pytest ]; then exit {pytest_exit}; fi\\nexit 0\\n\' > "$3/bin/python"\n'
        "  printf '#!/usr/bin/env bash\\nexit 0\\n' > \"$3/bin/pip\"\n"
        '  chmod +x "$3/bin/python" "$3/bin/pip"\n'
        "fi\n"
    )
    (bin_dir / "python3").write_text(script)
    (bin_dir / "python3").chmod(stat.S_IRWXU)


@pytest.mark.parametrize("pytest_exit, ci_exit", [(0, 0), (1, 1), (5, 5)])
def test_ci_fails_when_the_suite_fails_or_collects_nothing(tmp_path: Path, pytest_exit: int, ci_exit: int) -> None:
    _fake_tools(tmp_path / "bin", pytest_exit)
    env = dict(os.environ, PATH=f"{tmp_path / 'bin'}:{os.environ['PATH']}", CI_VENV=str(tmp_path / "venv"))
    result = subprocess.run(
        ["bash", str(ROOT / ".ci" / "run")], env=env, capture_output=True, text=True, timeout=60, check=False
    )
    assert result.returncode == ci_exit, result.stdout + result.stderr


def test_gitignore_ignores_virtual_environments() -> None:
    lines = (ROOT / ".gitignore").read_text().splitlines()
    assert ".venv/" in lines and "/venv/" in lines


def test_nothing_cites_files_the_repository_does_not_hold() -> None:
    # the development notes the code was written from are not part of the repository
    pattern = re.compile(r"spec\s*§|_spec\.md|shared/specs|\.\./shared|spec JSON", re.IGNORECASE)
    hits = [
        f"{p.relative_to(ROOT)}:{n}: {line.strip()}"
        for p in _text_files()
        for n, line in enumerate(p.read_text(errors="replace").splitlines(), 1)
        if pattern.search(line)
    ]
    assert not hits, "\n".join(hits)


def _required_modules() -> set[str]:
    """The project's packages and the import names of its declared dependencies."""
    names = {
        re.split(r"[<>=\[ ;]", d, maxsplit=1)[0].lower()
        for d in tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    }
    return {"dvlora", "endodac_recipe"} | {{"pillow": "PIL", "pyyaml": "yaml"}.get(n, n) for n in names}


def test_tests_read_only_files_of_the_repository_and_cannot_hide_failures() -> None:
    tests = [p for p in _text_files() if p.parent == ROOT / "tests" and p.suffix == ".py"]
    assert len(tests) > 10
    required = _required_modules()
    assert {"dvlora", "torch", "PIL", "yaml", "transformers"} <= required
    problems = []
    for path in tests:
        text = path.read_text()
        for module in re.findall(r"importorskip\(\s*[\"']([\w.]+)", text):
            if module.split(".")[0] in required:
                problems.append(f"{path.name}: importorskip({module!r}): a broken required package becomes a skip")
        for bad, why in (
            ("raises(Exception", "any error passes; name the type"),
            ('"/work/', "an absolute path to a development machine"),
            ("skipif(not ", "a missing fixture becomes a skip"),
        ):
            if bad in text:
                problems.append(f"{path.name}: {bad} ({why})")
    assert not problems, problems
    assert (ROOT / "tests" / "data" / "depth_anything_keys.json").is_file()


def test_benchmark_records_say_machine_date_and_command_not_how_they_were_made() -> None:
    pattern = re.compile(r"\bsession\b|device tool|\blent\b", re.IGNORECASE)
    hits = [
        f"{p.relative_to(ROOT)}:{n}: {line.strip()}"
        for p in _text_files()
        if "benchmarks" in p.parts
        for n, line in enumerate(p.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert not hits, "\n".join(hits)
