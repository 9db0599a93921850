"""Every command's --help says each default once, and only defaults worth saying."""

import re

import pytest

from jaxlos import cli


@pytest.mark.parametrize(
    "command", ["simulate", "reproduce", "sweep", "tune", "sensitivity", "fit"]
)
def test_help_says_each_default_once(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.run([command, "--help"])
    assert exit_.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines anywhere
    assert not re.search(r"\(default[^)]*\) \(default", text), text
    assert "(default: None)" not in text and "(default: False)" not in text


def test_help_keeps_the_defaults_it_has(capsys):
    with pytest.raises(SystemExit):
        cli.run(["simulate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: the config's)" in text
    assert "(default: runs/simulate/<config name>)" in text
    with pytest.raises(SystemExit):
        cli.run(["reproduce", "--help"])
    assert "(default: runs/reproduce)" in " ".join(capsys.readouterr().out.split())
