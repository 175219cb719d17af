"""Every command's ``--help`` is the text recorded in ``tests/cli/help/`` (at 100 columns).

The command line was split into a package of command families (issue 26) with no change to any
option or help text; these files pin that. A deliberate change to an option updates its file:
``COLUMNS=100 crfstereo COMMAND --help > tests/cli/help/top_COMMAND.txt``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from crfstereo.cli import COMMAND_ORDER, main

HELP = Path(__file__).parent / "help"
COMMANDS = [(), *((name,) for name in COMMAND_ORDER), ("bench", "crf"), ("bench", "sgm")]
COMMANDS.append(("bench", "pipeline"))


# argparse's layout differs between Python versions (3.13 reformatted usage lines): the texts
# were recorded with Python 3.11, the version CI runs.
RECORDED_WITH = (3, 11)
same_python = pytest.mark.skipif(
    sys.version_info[:2] != RECORDED_WITH,
    reason=f"help texts recorded with Python {RECORDED_WITH[0]}.{RECORDED_WITH[1]}",
)


def _file(command: tuple[str, ...]) -> Path:
    return HELP / ("_".join(("top", *command)) + ("_" if not command else "") + ".txt")


@same_python
@pytest.mark.parametrize("command", COMMANDS, ids=lambda command: " ".join(command) or "top")
def test_help_text_is_unchanged(command, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")
    with pytest.raises(SystemExit) as stop:
        main([*command, "--help"])
    assert stop.value.code == 0
    assert capsys.readouterr().out == _file(command).read_text()


def test_every_command_has_a_recorded_help_text():
    recorded = {path.name for path in HELP.glob("*.txt")}
    assert recorded == {_file(command).name for command in COMMANDS}
