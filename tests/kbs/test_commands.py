"""`kbs` finds its subcommands by name (entry-point group kbs.commands): each package owns its own."""

import subprocess
import sys

from kbs import commands
from kbs.errors import EXIT_USAGE


def _kbs(*args):
    return subprocess.run([sys.executable, "-m", "kbs", *args], capture_output=True, text=True, timeout=120)


def test_every_registered_command_loads_under_its_name():
    names = commands.registered()
    assert {"ontology", "train", "experiment", "query", "runs", "explain"} <= set(names)
    for name in names:
        cmd = commands.load(name)
        assert isinstance(cmd, commands.Command) and cmd.name == name and cmd.help


def test_each_package_registers_its_own_commands():
    owner = {name: value.split(":")[0] for name, value in commands.registered().items()}
    assert owner["explain"].startswith("explain.")
    assert owner["train"].startswith("rl.") and owner["experiment"].startswith("rl.")
    assert owner["query"].startswith("kbs.records.") and owner["runs"].startswith("kbs.records.")
    assert owner["ontology"] == "kbs.cli"


def test_unknown_command_lists_the_known_ones():
    out = _kbs("trian")
    assert out.returncode == EXIT_USAGE
    assert "no kbs command 'trian'" in out.stderr and "train" in out.stderr and "Traceback" not in out.stderr


def test_overview_lists_commands_and_exit_codes():
    out = _kbs("--help")
    assert out.returncode == 0
    for name in commands.registered():
        assert f"  {name} " in out.stdout
    assert "refused for safety" in out.stdout and "130" in out.stdout
