"""The documentation against the code: sizes of the README and the model card, no calendar
dates outside docs/experiments.md, every option a docs synopsis names exists in that command,
every option of every command is in docs/cli.md, the tests the docs cite exist, and the
README's first command prints the pose the README shows (run end to end)."""
from __future__ import annotations

import json
import re
from pathlib import Path

import click
import numpy as np
import pytest

from conftest import REPO_ROOT, run_cli
from vsmatch.cli import main

README = REPO_ROOT / "README.md"
MODEL_CARD = REPO_ROOT / "vsmatch" / "weights" / "MODEL_CARD.md"
DOCS = REPO_ROOT / "docs"
HISTORY = DOCS / "experiments.md"  # the one page where history (and dates) belong
DATE = re.compile(r"20[0-9]{2}-[01][0-9]-[0-3][0-9]")
OPTION = re.compile(r"(?<![\w-])--?[A-Za-z][\w-]*")


def _user_docs() -> list[Path]:
    """README, CONTRIBUTING, docs/*.md and the Markdown shipped in the package."""
    return [README, REPO_ROOT / "CONTRIBUTING.md", *sorted(DOCS.glob("*.md")),
            *sorted((REPO_ROOT / "vsmatch").rglob("*.md"))]


def _commands(group: click.Group = main, prefix: tuple[str, ...] = ()) -> dict[tuple[str, ...], click.Command]:
    """Every leaf command of the click app by its path, e.g. ("dataset", "build")."""
    out = {}
    for name, cmd in group.commands.items():
        if isinstance(cmd, click.Group):
            out.update(_commands(cmd, prefix + (name,)))
        else:
            out[prefix + (name,)] = cmd
    return out


def _options(cmd: click.Command) -> set[str]:
    return {o for p in cmd.params if isinstance(p, click.Option) for o in p.opts + p.secondary_opts}


def _code(text: str) -> list[str]:
    """The shell lines of a Markdown text: fenced blocks with their continuation lines joined
    (a trailing backslash, or an indented line that goes on a synopsis), and inline code."""
    lines: list[str] = []
    for block in re.findall(r"^```[^\n]*\n(.*?)^```", text, re.S | re.M):
        for raw in block.splitlines():
            if lines and (lines[-1].endswith("\\") or (raw[:1].isspace() and raw.strip()[:1] in "[-")):
                lines[-1] = lines[-1].rstrip("\\") + " " + raw.strip()
            else:
                lines.append(raw)
    without_blocks = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    lines += re.findall(r"`([^`\n]+)`", without_blocks)
    return lines


def _invocations(line: str):
    """(command path, options named) for every `vsmatch CMD ...` in one shell line; a command
    written as alternatives (`vsmatch pair|eval --precision`) gives each of them."""
    commands = _commands()
    groups = {path[0] for path in commands if len(path) > 1}
    for segment in re.split(r"&&|;|\s#\s|\s#$", line):
        m = re.search(r"(?:^|[\s(])vsmatch\s+([a-z|-]+)(?:\s+([a-z][a-z-]*))?", segment)
        if not m:
            continue
        opts = OPTION.findall(segment[m.end():])
        for name in m.group(1).split("|"):
            path = (name, m.group(2)) if name in groups else (name,)
            yield path, opts, commands


def test_readme_and_model_card_are_short() -> None:
    for path in (README, MODEL_CARD):
        n = len(path.read_text(encoding="utf-8").splitlines())
        assert n <= 150, f"{path.relative_to(REPO_ROOT)} has {n} lines (at most 150)"


def test_no_calendar_date_outside_the_experiments_page() -> None:
    found = [f"{p.relative_to(REPO_ROOT)}:{i}: {m.group(0)}"
             for p in _user_docs() if p != HISTORY
             for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
             for m in [DATE.search(line)] if m]
    assert not found, "calendar dates belong in docs/experiments.md only:\n" + "\n".join(found)


def test_every_option_of_a_docs_synopsis_exists() -> None:
    wrong, seen = [], 0
    for doc in _user_docs():
        for line in _code(doc.read_text(encoding="utf-8")):
            for path, opts, commands in _invocations(line):
                cmd = commands.get(path)
                if cmd is None:
                    if path[0].isupper():  # a placeholder: `vsmatch COMMAND --help`
                        continue
                    wrong.append(f"{doc.name}: no command `vsmatch {' '.join(path)}` ({line.strip()})")
                    continue
                seen += 1
                known = _options(cmd) | {"--help"}
                wrong += [f"{doc.name}: `vsmatch {' '.join(path)}` has no option {o}"
                          for o in opts if o not in known]
    assert seen > 30, f"only {seen} command lines found: the parser no longer reads the docs"
    assert not wrong, "\n".join(wrong)


def test_every_option_of_every_command_is_in_its_cli_synopsis() -> None:
    """docs/cli.md's synopses, together, name every option of every command (`-q` or `--quiet`)."""
    text = (DOCS / "cli.md").read_text(encoding="utf-8")
    blocks = "".join(f"```\n{b}```\n" for b in re.findall(r"^```[^\n]*\n(.*?)^```", text, re.S | re.M))
    named: dict[tuple[str, ...], set[str]] = {}
    for line in _code(blocks):
        for path, opts, _ in _invocations(line):
            named.setdefault(path, set()).update(opts)
    missing = [f"vsmatch {' '.join(path)} {p.opts[-1]}" for path, cmd in _commands().items()
               for p in cmd.params if isinstance(p, click.Option)
               and not set(p.opts + p.secondary_opts) & named.get(path, set())]
    assert not missing, "no synopsis in docs/cli.md names:\n" + "\n".join(missing)


def test_the_tests_the_docs_cite_exist() -> None:
    cited = [(doc, f, name) for doc in _user_docs()
             for f, name in re.findall(r"(tests/test_\w+\.py)::(\w+)", doc.read_text(encoding="utf-8"))]
    assert cited, "no test cited (docs/intrinsics.md cites the PNG regression tests)"
    for doc, f, name in cited:
        source = (REPO_ROOT / f).read_text(encoding="utf-8")
        m = re.search(rf"((?:^@.*\n)*)^def {name}\(", source, re.M)
        assert m, f"{doc.name} cites {f}::{name}, which does not exist"
        assert "xfail" not in m.group(1), f"{doc.name} cites {f}::{name} as a passing test; it is xfail"


def test_tracked_training_folder_stays_small() -> None:
    """Run outputs (weights, logs) go to runs/ and out/, not training/."""
    files = [p for p in (REPO_ROOT / "training").rglob("*")
             if p.is_file() and "__pycache__" not in p.parts]
    total = sum(p.stat().st_size for p in files)
    assert total <= 1_000_000, f"training/ holds {total} bytes"
    assert not [p for p in files if p.suffix in {".safetensors", ".pt", ".pth", ".csv"}]


def _readme_first_command() -> tuple[list[str], np.ndarray]:
    """The arguments of the README's first `vsmatch pair` command and the 3x4 [R|t] it shows."""
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## Two commands"):]
    blocks = re.findall(r"^```[^\n]*\n(.*?)^```", section, re.S | re.M)
    cmd = next(b for b in blocks if "vsmatch pair" in b)
    args = cmd.split("vsmatch pair", 1)[1].split("&&")[0].split()
    shown = blocks[blocks.index(cmd) + 1]
    rows = [[float(x) for x in re.findall(r"-?\d+\.\d+", line)]
            for line in shown.splitlines() if line.count("│") == 5]
    return args, np.array(rows[:3])


def test_readme_first_command_prints_the_pose_shown(tmp_path: Path) -> None:
    args, shown = _readme_first_command()
    assert shown.shape == (3, 4), "the README's first output block has no 3x4 pose table"
    out = tmp_path / "pose.json"
    r = run_cli("pair", *args, "--json", out, "-q")
    assert r.returncode == 0, r.stderr
    pose = json.loads(out.read_text())
    Rt = np.hstack([np.array(pose["R"]), np.array(pose["t"]).reshape(3, 1)])
    assert np.abs(Rt - shown).max() < 1e-3, f"vsmatch pair prints\n{Rt}\nthe README shows\n{shown}"
