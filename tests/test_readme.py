"""The README's commands, run as written, so that the README cannot drift from the code.

Every ``fapl …`` command in a code block or an inline code span must parse with the real
argument parser; every ``make X`` must be a target (``make -n``); and the sections a
newcomer pastes in their first minutes run for real, in a fresh directory, in one shell
whose PATH is set up as the README says (``source .venv/bin/activate``): the labelling
walkthrough with curl against a real ``fapl run`` on a free port, the export, the raters
command, ``fapl demo`` and a small ``fapl eval``. Outputs shown in the README must match
what the commands print (``…`` stands for anything, ids and the display order are examples).

Where the test changes a command it says so in SUBSTITUTIONS; sections it only parses say why
in PARSE_ONLY. A new README section with commands must be added to one of the two.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from fapl.cli import build_parser

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()
BIN = Path(sys.executable).parent  # the venv the suite runs in, i.e. what `activate` puts on PATH
README_PORT = "http://127.0.0.1:8000"

# Sections whose commands run for real, in this order, in one fresh directory.
RUN_SECTIONS = ("Label a pair (HTTP API)", "Export the preference dataset", "Simulate and evaluate")
# Sections whose commands are only parsed, and why.
PARSE_ONLY = {
    "Quickstart": "make targets: checked with make -n; `source` is how this test sets PATH",
    "Train": "minutes to hours; tests/trainer run the same loop small",
}
# (README text, what the test runs instead, why).
SUBSTITUTIONS = (
    ("--episodes 500", "--episodes 2", "500 test cases take minutes; 2 show the command works"),
    ("fapl raters add NAME", "fapl raters add alice", "NAME is a placeholder"),
)


@dataclass
class Command:
    text: str  # as in the README (continuation lines joined with their backslashes)
    section: str
    output: list[str] = field(default_factory=list)  # lines the README shows after it


def _sections(text: str) -> Iterator[tuple[str, str]]:
    for part in re.split(r"^## ", text, flags=re.M)[1:]:
        title, _, body = part.partition("\n")
        yield title.strip(), body


def code_commands(text: str = README) -> list[Command]:
    """The commands of every fenced code block: ``$ `` lines in console blocks, every line
    of plain blocks; a line ending in a backslash continues on the next."""
    commands: list[Command] = []
    for title, body in _sections(text):
        for lang, block in re.findall(r"^```(\w*)\n(.*?)^```", body, flags=re.M | re.S):
            lines = block.splitlines()
            i = 0
            while i < len(lines):
                line = lines[i]
                prompt = lang == "console"
                if prompt and not line.startswith("$ "):
                    if commands and line.strip():
                        commands[-1].output.append(line)
                    i += 1
                    continue
                cmd = line[2:] if prompt else line
                while cmd.endswith("\\") and i + 1 < len(lines):
                    i += 1
                    cmd += "\n" + lines[i]
                if cmd.strip():
                    commands.append(Command(cmd, title))
                i += 1
    return commands


def inline_commands(text: str = README) -> list[Command]:
    """Inline code spans that are commands: `fapl …` and `make …`."""
    return [
        Command(span, title)
        for title, body in _sections(text)
        for span in re.findall(
            r"`((?:fapl|make) [^`]+)`", re.sub(r"```.*?```", "", body, flags=re.S)
        )
    ]


def _words(command: str) -> list[str]:
    return shlex.split(command.replace("\\\n", " "), comments=True)


def _fapl_argvs(commands: list[Command]) -> list[list[str]]:
    """The fapl argument vectors in ``commands``, also inside pipelines and $(...)."""
    argvs = []
    for c in commands:
        for segment in re.split(r"[|;&]|\$\(", c.text):
            try:
                words = _words(segment)
            except ValueError:  # a quote opened in another segment
                continue
            if words and Path(words[0]).name == "fapl":
                argvs.append(words[1:])
    return argvs


def test_the_readme_says_how_to_put_fapl_on_path_before_using_it():
    commands = code_commands()
    first_fapl = next(i for i, c in enumerate(commands) if _words(c.text)[:1] == ["fapl"])
    activate = [i for i, c in enumerate(commands) if _words(c.text)[:1] == ["source"]]
    assert activate and activate[0] < first_fapl, "`source .venv/bin/activate` must come first"
    (path,) = _words(commands[activate[0]].text)[1:]
    venv = re.search(r"^VENV \?= (\S+)$", (REPO / "Makefile").read_text(), flags=re.M)
    assert venv and path == f"{venv.group(1)}/bin/activate", path
    assert (BIN / "activate").exists()  # what a venv has: the suite's own stands in for .venv


def test_every_fapl_command_in_the_readme_parses():
    argvs = _fapl_argvs(code_commands() + inline_commands())
    named = {a[0] for a in argvs}
    # The README walks through all of these; a parser that lost one fails here.
    assert {"run", "raters", "export", "demo", "eval", "train", "serve"} <= named, named
    parser = build_parser()
    for argv in argvs:
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:
            assert exc.code == 0 and "--help" in argv, f"`fapl {shlex.join(argv)}` does not parse"
            continue
        assert getattr(args, "handler", None), f"`fapl {shlex.join(argv)}` names no command"


def test_every_make_target_in_the_readme_exists():
    targets = {
        w[1]
        for c in code_commands() + inline_commands()
        if (w := _words(c.text))[:1] == ["make"] and len(w) > 1
    }
    assert {"run", "test", "lint"} <= targets, targets
    for target in sorted(targets):
        r = subprocess.run(["make", "-n", target], cwd=REPO, capture_output=True, text=True)
        assert r.returncode == 0, (target, r.stderr)
    recipe = subprocess.run(["make", "-n", "run"], cwd=REPO, capture_output=True, text=True)
    assert "fapl run --dir runs" in recipe.stdout  # what the README says `make run` is
    assert "make run` (= `fapl run --dir runs`)" in README


def test_every_section_with_commands_is_run_or_says_why_not():
    sections = {c.section for c in code_commands()}
    assert sections == set(RUN_SECTIONS) | set(PARSE_ONLY), sections


def test_the_section_the_service_page_points_at_exists():
    from server.api.home import WALKTHROUGH_SECTION

    assert WALKTHROUGH_SECTION in dict(_sections(README)), WALKTHROUGH_SECTION


# -- running them -----------------------------------------------------------------------------


def _pattern(expected: str) -> re.Pattern[str]:
    """A regex for an output line shown in the README: ``…`` is anything; the values of
    ``id``/``query_id`` and of ``display_order`` are examples."""
    expected = re.sub(r"\s*…\s*", "…", expected.strip())
    expected = re.sub(r'"(id|query_id)":\d+', r'"\1":#INT#', expected)
    expected = re.sub(r'"display_order":"(AB|BA)"', '"display_order":#ORDER#', expected)
    parts = re.split(r"(…|#INT#|#ORDER#)", expected)
    tokens = {"…": ".*?", "#INT#": r"\d+", "#ORDER#": '"(?:AB|BA)"'}
    return re.compile("".join(tokens.get(p, re.escape(p)) for p in parts))


def _substitute(command: str, base_url: str) -> str:
    for before, after, _why in SUBSTITUTIONS:
        command = command.replace(before, after)
    return command.replace(README_PORT, base_url)


def _shell_env() -> dict[str, str]:
    """The environment after `source .venv/bin/activate`, with the suite's venv."""
    env = dict(os.environ)
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    env["VIRTUAL_ENV"] = str(BIN.parent)
    return env


def run_in_one_shell(commands: list[str], cwd: Path, timeout: float = 240) -> list[str]:
    """Run ``commands`` in one bash (variables carry over); returns each one's output."""
    marker = "@@fapl-readme-command-done@@"
    script = "".join(f"{c}\nprintf '\\n{marker}\\n'\n" for c in commands)
    r = subprocess.run(
        ["bash", "-c", script],
        cwd=cwd,
        env=_shell_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert r.returncode == 0, r.stderr
    outputs = r.stdout.split(f"\n{marker}\n")
    assert len(outputs) == len(commands) + 1, r.stdout
    return [o.strip("\n") for o in outputs[:-1]]


@contextmanager
def fapl_run(cwd: Path, *extra: str, timeout: float = 180) -> Iterator[str]:
    """The README's `fapl run --dir runs` (= make run) on a free port; yields its URL."""
    fapl = BIN / "fapl"
    assert fapl.exists(), f"{fapl}: the fapl console script is not installed"
    log = cwd / "fapl-run.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [str(fapl), "run", "--dir", "runs", "--api-port", "0", *extra],
            cwd=cwd,
            env=_shell_env(),
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + timeout
        while not (found := re.search(r"listening on (\S+)", log.read_text())):
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.1)
        yield found.group(1)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # Ctrl-C, as the README says
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _check_outputs(commands: list[Command], outputs: list[str]) -> None:
    for command, got in zip(commands, outputs, strict=True):
        if not command.output:
            continue
        lines = got.splitlines()
        assert len(lines) == len(command.output), (command.text, got)
        for expected, actual in zip(command.output, lines, strict=True):
            assert _pattern(expected).fullmatch(actual), (command.text, expected, actual)


def test_the_readme_runs_as_written(tmp_path):
    """From labelling to the dataset export and the simulator, in one fresh directory."""
    by_section = {s: [c for c in code_commands() if c.section == s] for s in RUN_SECTIONS}
    assert all(by_section.values()), by_section
    # `fapl run` (make run): one demo episode per behaviour is enough to have pairs.
    with fapl_run(tmp_path, "--episodes", "1") as base_url:
        home = subprocess.run(["curl", "-s", base_url + "/"], capture_output=True, text=True)
        assert "/docs" in home.stdout and "runs/admin-token" in home.stdout  # the page the
        # README points at
        label = by_section["Label a pair (HTTP API)"]
        outputs = run_in_one_shell([_substitute(c.text, base_url) for c in label], tmp_path)
        _check_outputs(label, outputs)
        pair = json.loads((tmp_path / "runs" / "pair.json").read_text())["pair"]
        judgement = json.loads(outputs[-1])
        assert judgement["query_id"] == pair["query_id"] and judgement["preference"] == 1.0

        export = by_section["Export the preference dataset"]
        _check_outputs(export, run_in_one_shell([c.text for c in export], tmp_path))
        rows = pq.read_table(tmp_path / "runs" / "export" / "judgements.parquet").to_pylist()
        assert [r["query_id"] for r in rows] == [pair["query_id"]]

        (raters,) = [c for c in inline_commands() if c.text.startswith("fapl raters add")]
        (out,) = run_in_one_shell([_substitute(raters.text, base_url)], tmp_path)
        token = re.search(r"fapl_[\w-]{20,}", out)
        assert token, out
        me = subprocess.run(
            ["curl", "-s", "-H", f"Authorization: Bearer {token.group()}", base_url + "/api/v1/me"],
            capture_output=True,
            text=True,
        )
        assert json.loads(me.stdout)["name"] == "alice"

    run_demo = (tmp_path / "runs" / "run-demo" / "episode.gif").read_bytes()
    simulate = by_section["Simulate and evaluate"]
    commands = [_substitute(c.text, README_PORT) for c in simulate]
    _check_outputs(simulate, run_in_one_shell(commands, tmp_path))
    assert (tmp_path / "runs" / "demo" / "episode.gif").stat().st_size > 0
    report = json.loads((tmp_path / "runs" / "orca5.json").read_text())
    assert len(report["episodes"]) == 2
    # `fapl demo --out runs/demo` leaves `fapl run`'s own animation alone (and a second
    # `fapl run` leaves runs/demo alone: tests/test_run.py).
    assert (tmp_path / "runs" / "run-demo" / "episode.gif").read_bytes() == run_demo


@pytest.mark.parametrize(("before", "after", "why"), SUBSTITUTIONS)
def test_every_substitution_still_applies(before, after, why):
    assert before in README, f"{before!r} ({why}) is no longer in the README"
