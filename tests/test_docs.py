"""The docs stay true: every flag is documented, every command shown parses, the API example runs."""

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "hardware" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _parsers():
    from jaxgrasp_hand.cli import build_parser as hand_parser

    from jaxgrasp.cli import build_parser

    return {"jaxgrasp": build_parser(), "jaxgrasp-hand": hand_parser()}


def _subparsers(p):
    import argparse

    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            return a.choices
    return {}


def test_every_flag_is_in_the_cli_reference():
    text = (ROOT / "docs" / "cli.md").read_text()
    missing = []
    for prog, p in _parsers().items():
        for name, sp in _subparsers(p).items():
            assert f"{prog} {name}" in text, f"{prog} {name} is not in docs/cli.md"
            for a in sp._actions:
                for flag in a.option_strings:
                    if flag.startswith("--") and flag != "--help" and f"`{flag}" not in text:
                        missing.append(f"{prog} {name} {flag}")
    assert not missing, missing


def _command_lines():
    """Every `jaxgrasp …` / `jaxgrasp-hand …` line inside a fenced code block of the docs."""
    out = []
    for doc in DOCS:
        blocks = re.findall(r"```(?:bash|sh)?\n(.*?)```", doc.read_text(), flags=re.S)
        for b in blocks:
            for line in b.replace("\\\n", " ").splitlines():
                for part in re.split(r"&&|;", line.split("#")[0]):
                    part = part.strip()
                    if part.startswith(("jaxgrasp ", "jaxgrasp-hand ", "srun jaxgrasp ")):
                        out.append((doc.name, part.removeprefix("srun ")))
    return out


COMMANDS = _command_lines()


def test_docs_show_commands():
    assert len(COMMANDS) >= 20
    assert any(c.startswith("jaxgrasp trial") for _, c in COMMANDS)


@pytest.mark.parametrize("doc, line", COMMANDS, ids=[f"{d}:{c[:60]}" for d, c in COMMANDS])
def test_documented_command_parses(doc, line):
    words = shlex.split(line.replace("$SCRATCH", "/scratch"))
    # placeholders in the docs (CONFIG, DIR, P, I, …) stand for real values
    fill = {"P": "2", "I": "0", "N": "4"}
    words = [fill.get(w, w) for w in words]
    words = [w.replace("[--dry-run]", "--dry-run") for w in words if w not in ("[--dry-run]",)]
    parser = _parsers()[words[0]]
    try:
        parser.parse_args(words[1:])
    except SystemExit as e:
        raise AssertionError(f"{doc}: `{line}` does not parse") from e


def test_api_example_runs(tmp_path):
    code = re.search(r"```python\n(.*?)```", (ROOT / "docs" / "api.md").read_text(), flags=re.S).group(1)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("μ = ")]
    assert len(lines) == 3 and all("feasible" in ln for ln in lines), r.stdout
