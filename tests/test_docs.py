"""The docs are held to the code: every code block of docs/writing-plugins.md runs.

Blocks with ``title="path"`` are written to that path in a scratch folder; ``bash`` blocks run
there line by line; a ``text`` block right after a ``bash`` block lists lines that must appear in
its output (whitespace collapsed). ``pip install -e DIR`` is run as a real install into a scratch
``--target`` folder put on PYTHONPATH, so the test never changes the project's environment.

The README's commands need trained runs, so only its policy example's paths are checked: ``eval`` and
``eval-table`` read where ``train policy`` writes.
"""

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"```(\w+)(?: title=\"([^\"]+)\")?\n(.*?)```", re.S)


def blocks(doc: str):
    return [(m.group(1), m.group(2), m.group(3)) for m in BLOCK.finditer((ROOT / doc).read_text())]


def squash(text: str) -> str:
    return " ".join(text.split())


@pytest.mark.parametrize("doc", ["docs/writing-plugins.md"])
def test_doc_code_blocks_run(doc, tmp_path):
    site = tmp_path / "site"
    bindir = str(Path(sys.executable).parent)
    env = {**os.environ, "PATH": f"{bindir}:{os.environ['PATH']}", "PYTHONPATH": str(site)}
    env.pop("COGROBOT_DISABLED_PLUGINS", None)
    items = blocks(doc)
    assert any(lang == "bash" for lang, _, _ in items), f"{doc} has no commands to run"
    last_output = None
    for lang, title, body in items:
        if title:
            path = tmp_path / title
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(body)
        elif lang == "bash":
            last_output = ""
            for line in filter(None, (x.strip() for x in body.splitlines())):
                m = re.fullmatch(r"pip install -e (\S+)", line)
                if m:
                    line = f"{sys.executable} -m pip install -q --no-deps --no-build-isolation --target {site} {m[1]}"
                r = subprocess.run(["bash", "-c", line], cwd=tmp_path, env=env, capture_output=True, text=True)
                assert r.returncode == 0, f"{doc}: `{line}` failed:\n{r.stdout}\n{r.stderr}"
                last_output += r.stdout + r.stderr
        elif lang == "text":
            assert last_output is not None, f"{doc}: a text block must follow a bash block"
            for want in filter(None, (x.strip() for x in body.splitlines())):
                assert squash(want) in squash(last_output), f"{doc}: expected {want!r} in:\n{last_output}"
            last_output = None


def readme_commands() -> dict[str, list[list[str]]]:
    """``"train policy"``, ``"eval"``, ... -> the README's command lines of that subcommand, as tokens."""
    out: dict[str, list[list[str]]] = {}
    for lang, _, body in blocks("README.md"):
        if lang != "bash":
            continue
        for line in body.splitlines():
            tokens = shlex.split(line, comments=True)
            if tokens[:1] != ["cogrobot"] or len(tokens) < 2:
                continue
            two = " ".join(tokens[1:3])
            key = two if two in ("train policy", "policy goals") else tokens[1]
            out.setdefault(key, []).append(tokens)
    return out


def option(tokens: list[str], name: str) -> str | None:
    return tokens[tokens.index(name) + 1] if name in tokens else None


def test_readme_policy_example_evaluates_what_it_trained():
    from cogrobot.config import load_config

    cmds = readme_commands()
    (train,) = cmds["train policy"]
    default = load_config()
    run_dir = Path(option(train, "--run-dir") or Path(default.output_dir) / default.name)
    (ev,) = cmds["eval"]
    assert Path(option(ev, "--policy")) == run_dir, "README: `eval --policy` is not the run `train policy` wrote"
    (table,) = cmds["eval-table"]
    for pattern in table[2:]:
        assert Path(pattern).parent == run_dir / "eval", f"README: `eval-table {pattern}` is not under {run_dir}/eval"
