import subprocess
import sys

from ablate.cli import COMMANDS, main


def test_help_lists_every_command(capsys):
    assert main([]) == 2
    out = capsys.readouterr().out
    assert all(name in out for name in COMMANDS)


def test_python_dash_m_entry_point():
    r = subprocess.run([sys.executable, "-m", "ablate", "config"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "train.epochs" in r.stdout


def test_bad_set_value_is_a_clear_error(capsys):
    assert main(["config", "--set", "train.epochs=lots"]) == 2
    assert "train.epochs" in capsys.readouterr().err
