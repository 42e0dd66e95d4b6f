"""The README stays true: every code block in it runs (or, marked not run with a reason, its
``recal`` lines still parse), it opens with the two set-up commands, it stays short, and its
links and picture exist. The python blocks of docs/ run too."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TEXT = README.read_text()
SETUP = ("python3 -m venv .venv && .venv/bin/pip install -e . && .venv/bin/recal demo",
         'python3 -m venv .venv && .venv/bin/pip install -e ".[test]" -c tests/constraints.txt && .venv/bin/pytest')
NOT_RUN = re.compile(r"<!-- readme-test: not run \((?P<reason>[^)]+)\)[^>]*-->\s*$")


def fenced_blocks(text: str):
    """(language, code, reason it is not run or None, line number) of each ``` block."""
    lines = text.split("\n")
    blocks, i = [], 0
    while i < len(lines):
        match = re.match(r"^```(\w*)\s*$", lines[i])
        if not match or not match.group(1):
            i += 1
            continue
        start = i
        j = i + 1
        while not lines[j].startswith("```"):
            j += 1
        before = next((lines[k] for k in range(start - 1, -1, -1) if lines[k].strip()), "")
        skip = NOT_RUN.match(before)
        blocks.append((match.group(1), "\n".join(lines[start + 1:j]), skip.group("reason") if skip else None, start + 1))
        i = j + 1
    return blocks


BLOCKS = fenced_blocks(TEXT)
PYTHON = [b for b in BLOCKS if b[0] == "python"]
SHELL = [b for b in BLOCKS if b[0] in ("bash", "sh", "shell")]


def recal_lines(code: str) -> list[list[str]]:
    """The argv (after ``recal``) of every recal command in a shell block or a text."""
    out = []
    for line in code.replace("\\\n", " ").split("\n"):
        for part in re.split(r"&&|;", line.split("#")[0]):
            words = shlex.split(part)
            if words and Path(words[0]).name == "recal":
                out.append(words[1:])
    return out


def _recal_executable() -> list[str]:
    script = Path(sys.executable).with_name("recal")
    if script.is_file():
        return [str(script)]
    return [sys.executable, "-c", "import sys; from recal.evaluations.cli import main; sys.exit(main())"]


def test_the_readme_opens_with_the_two_setup_commands():
    indented = [line[4:] for line in TEXT.split("\n")[:12] if line.startswith("    ")]
    assert tuple(indented[:2]) == SETUP
    assert TEXT.index(SETUP[0]) < TEXT.index("```")  # before any other code


def test_the_setup_commands_stay_true():
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert "test" in project["optional-dependencies"]  # ".[test]"
    assert project["scripts"]["recal"] == "recal.evaluations.cli:main"
    from recal.evaluations.cli import build_parser

    build_parser().parse_args(["demo"])  # what the first command runs
    assert SETUP[1] in (ROOT / ".ci" / "run").read_text()  # CI runs the README's test command


def test_the_test_constraints_fit_the_project_ranges():
    import tomllib

    from packaging.requirements import Requirement

    pins = {}
    for line in (ROOT / "tests" / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, _, version = line.partition("==")
            pins[name.strip()] = version.strip()
    assert {"numpy", "mujoco", "coal", "pin", "daqp", "torch"} <= set(pins)
    for text in tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]:
        req = Requirement(text)
        if req.name in pins:
            assert req.specifier.contains(pins[req.name]), f"{req.name}=={pins[req.name]} outside {req.specifier}"


def test_the_readme_is_short():
    assert len(TEXT.split("\n")) < 250


def test_every_block_is_run_or_says_why_not():
    assert PYTHON and SHELL
    for language, code, reason, line in BLOCKS:
        assert language in ("python", "bash", "sh", "shell"), f"README line {line}: untested block language {language!r}"
        assert language != "python" or reason is None, f"README line {line}: every python block runs"


@pytest.mark.parametrize("block", PYTHON, ids=[f"line{b[3]}" for b in PYTHON])
def test_python_block_runs(block, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a snippet that writes files writes them here
    exec(compile(block[1], f"README.md:{block[3]}", "exec"), {"__name__": "readme"})


@pytest.mark.parametrize("block", SHELL, ids=[f"line{b[3]}" for b in SHELL])
def test_shell_block_runs_or_parses(block, tmp_path):
    from recal.evaluations.cli import build_parser

    _, code, reason, line = block
    commands = recal_lines(code)
    assert commands, f"README line {line}: a shell block with no recal command"
    for argv in commands:
        try:
            build_parser().parse_args(argv)
        except SystemExit as exc:  # --help exits 0
            assert exc.code == 0, f"README line {line}: recal {' '.join(argv)} does not parse"
    if reason is not None:
        return
    for argv in commands:
        done = subprocess.run(_recal_executable() + argv, cwd=tmp_path, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, f"README line {line}: recal {' '.join(argv)}\n{done.stderr[-2000:]}"


def test_inline_recal_commands_parse():
    """Commands quoted inline (the picture's caption, the prose) parse too."""
    from recal.evaluations.cli import build_parser

    inline = [m.group(1) for m in re.finditer(r"`(recal [^`]+)`", TEXT.replace("\n", " "))]
    assert any("render" in c for c in inline)
    for command in inline:
        argv = shlex.split(command)[1:]
        if not any(a.startswith("--") for a in argv) or "..." in argv or any(re.fullmatch(r"[A-Z]+", a) for a in argv):
            continue  # a subcommand named in prose, an elided or a placeholder command (DIR, FILE)
        try:
            build_parser().parse_args(argv)
        except SystemExit as exc:
            assert exc.code == 0, f"`{command}` does not parse"


def test_links_and_the_picture_exist():
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", TEXT):
        if "://" not in target:
            assert (ROOT / target).exists(), target
    picture = ROOT / "docs/images/reach-held-hard.png"
    assert picture.stat().st_size < 300_000


def test_the_docs_links_exist():
    docs = sorted((ROOT / "docs").glob("*.md"))
    assert {"experiments.md", "protocol.md", "students.md", "robot.md", "safety.md"} <= {d.name for d in docs}
    for doc in docs:
        for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", doc.read_text()):
            if "://" not in target:
                assert (doc.parent / target).exists(), f"{doc.name}: {target}"


DOCS = [doc for doc in sorted((ROOT / "docs").glob("*.md"))
        if any(block[0] == "python" for block in fenced_blocks(doc.read_text()))]


@pytest.mark.parametrize("doc", DOCS, ids=[d.name for d in DOCS])
def test_docs_python_blocks_run_in_order(doc, tmp_path, monkeypatch):
    """A page's blocks share one namespace, as a reader runs them top to bottom."""
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "docs"}
    for language, code, _, line in fenced_blocks(doc.read_text()):
        if language == "python":
            exec(compile(code, f"docs/{doc.name}:{line}", "exec"), namespace)
