"""Every command of the one `intentd` CLI exists, answers --help and names its options."""
import subprocess
import sys

import pytest

from intentd.tools.cli import COMMANDS, NESTED

ALL = [[name] for name in COMMANDS] + [[g, s] for g, table in NESTED.items() for s in table]


@pytest.mark.parametrize("words", ALL, ids=lambda w: " ".join(w))
def test_help(words):
    out = subprocess.run([sys.executable, "-m", "intentd.tools.cli", *words, "--help"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "usage: intentd " + " ".join(words) in out.stdout


def test_top_level_help_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "intentd.tools.cli", "--help"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0
    for name in list(COMMANDS) + list(NESTED):
        assert name in out.stdout
