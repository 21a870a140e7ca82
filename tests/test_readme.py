"""The README's command lines work as written from a fresh clone: `.venv/bin/toolbox`, with arguments the CLI accepts."""

import configparser
import re
import shlex
from pathlib import Path

import pytest

from toolbox.cli import build_parser, main

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text(encoding="utf-8")


def bash_lines() -> list[str]:
    blocks = re.findall(r"```bash\n(.*?)```", README, flags=re.S)
    return [line.split("#", 1)[0].strip() for block in blocks for line in block.splitlines() if line.strip()]


def toolbox_commands() -> list[str]:
    return [line for line in bash_lines() if re.match(r"(\S*/)?toolbox\b", line)]


def test_the_readme_shows_toolbox_commands():
    assert len(toolbox_commands()) >= 5


@pytest.mark.parametrize("line", toolbox_commands())
def test_each_command_runs_from_a_fresh_clone(line):
    # a fresh clone has no `toolbox` on PATH: the Makefile and the install lines create .venv/bin/toolbox
    assert line.startswith(".venv/bin/toolbox "), f"{line!r} needs .venv/bin/toolbox (or an activated .venv)"
    words = shlex.split(line)[1:]
    # optional parts are shown as [--flag value]: parse without them and with them
    without = shlex.split(re.sub(r"\[[^\]]*\]", "", line))[1:]
    with_all = shlex.split(line.replace("[", "").replace("]", ""))[1:]
    for argv in {tuple(without), tuple(with_all)}:
        build_parser().parse_args(list(argv))  # SystemExit (a test error) on anything the CLI rejects
    assert words


def test_the_console_script_is_named_toolbox():
    config = configparser.ConfigParser()
    config.read(ROOT / "setup.cfg")
    scripts = config["options.entry_points"]["console_scripts"]
    assert re.search(r"^\s*toolbox\s*=\s*toolbox\.cli:main\s*$", scripts, flags=re.M)
    assert ".venv" in (ROOT / "Makefile").read_text()


def test_the_certify_line_prints_what_the_readme_says(capsys):
    line = next(line for line in toolbox_commands() if " certify " in line)
    assert main(shlex.split(line)[1:]) == 0
    assert "1−ε = 97.3" in capsys.readouterr().out  # the README's 97.34 % (four decimals printed)
