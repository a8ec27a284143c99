import subprocess
import sys

from kbs.errors import EXIT_ONTOLOGY, EXIT_USAGE
from tests.conftest import ONTOLOGIES


def kbs_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "kbs", *args], capture_output=True, text=True, cwd=cwd, timeout=300)


def test_ontology_check_prints_what_was_loaded():
    out = kbs_cli("ontology", "check", str(ONTOLOGIES), "--verify", "3")
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "HermiT found the ontologies consistent" in text
    assert "right ⊑ HorizontalMove ⊑ Move ⊑ Action" in text
    assert "vonNeumann4" in text and "ConflictBlockedOption" in text and "step limit: 100" in text
    assert "step_cost" in text and "3 agree with the compiled tables" in text
    assert "checked: legal actions" in text and "checked: blocking rules" in text
    assert "checked: conflict-free cells" in text and "checked: captures" in text
    from kbs.verify import registered_engines

    if registered_engines():  # rl's game core, registered by the installed kbs (pyproject's kbs.verify_engines)
        assert "checked: legal actions and captures also as the game core computes them" in text
        assert "checked: conflict outcomes: " in text and "checked: reward components: " in text
        assert "checked: distance rewards: distance_cost (BlockingCellDistanceEvent)" in text
        assert "not checked" not in text  # every reward component of the shipped game is held against HermiT
    else:  # an install older than the entry point: the step is not checked, and it says how to fix that
        assert "not checked: conflict outcomes and reward components: no engine of the game's step" in text
        assert "reinstall kbs: pip install -e ." in text
    assert text.rstrip().endswith("ok")


def test_ontology_check_fails_on_a_broken_file(onto_copy):
    p = onto_copy / "state.owl"
    p.write_text(p.read_text().replace("</owl:Class>", "</owl:Clas>", 1))
    out = kbs_cli("ontology", "check", str(onto_copy))
    assert out.returncode == EXIT_ONTOLOGY == 4
    assert "PROBLEM" in out.stderr and "state.owl:" in out.stderr and "malformed XML" in out.stderr
    assert "Traceback" not in out.stderr


def test_ontology_path():
    out = kbs_cli("ontology", "path", "left", str(ONTOLOGIES))
    assert out.returncode == 0 and out.stdout.strip() == "left ⊑ HorizontalMove ⊑ Move ⊑ Action"
    bad = kbs_cli("ontology", "path", "jump", str(ONTOLOGIES))
    assert bad.returncode == EXIT_USAGE and "not an action" in bad.stderr


def test_ontology_check_refuses_a_negative_verify_count():
    out = kbs_cli("ontology", "check", "--verify", "-1")
    assert out.returncode == EXIT_USAGE and "must be 0 or more states" in out.stderr and "ok" not in out.stdout


def test_a_full_disk_under_any_command_is_one_error_line_not_a_traceback(tmp_path):
    """Any command whose write meets ENOSPC (here its output goes to /dev/full, a real ENOSPC) exits 7
    with one line; before, a traceback (a full disk under `kbs ontology check --verify` showed one)."""
    (tmp_path / "r" / "store").mkdir(parents=True)
    with open("/dev/full", "w") as full:
        out = subprocess.run(
            [sys.executable, "-m", "kbs", "runs", "list", "--runs-dir", str(tmp_path)],
            stdout=full, stderr=subprocess.PIPE, text=True, timeout=120,
        )  # fmt: skip
    assert out.returncode == 7, out.stderr
    assert out.stderr.startswith("error: the disk is full (No space left on device") and "Traceback" not in out.stderr
