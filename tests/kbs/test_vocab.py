import pytest

from kbs import vocabgen
from kbs.vocab import ACT, PU, ST


def test_vocab_module_matches_the_ontologies():
    assert vocabgen.main(["--check"]) == 0


def test_plain_iris_need_no_rdflib():
    import subprocess
    import sys

    code = "import sys, kbs.vocab as v; print(v.term('ACT', 'right'), 'rdflib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60).stdout.split()
    assert out == ["https://w3id.org/kbs/action#right", "False"]
    with pytest.raises(AttributeError):
        __import__("kbs.vocab").vocab.term("ACT", "rigth")


def test_closed_namespaces_refuse_unknown_terms():
    assert str(ACT.right) == "https://w3id.org/kbs/action#right"
    assert str(ST.ConflictCell).endswith("state#ConflictCell") and str(PU.CapturedPrey).endswith("#CapturedPrey")
    with pytest.raises(AttributeError):
        ACT.rigth  # noqa: B018


def test_drift_is_detected(tmp_path, monkeypatch):
    from tests.conftest import ONTOLOGIES

    stale = vocabgen.render(ONTOLOGIES).replace('            "right",\n', "")
    monkeypatch.setattr(vocabgen, "TARGET", tmp_path / "vocab.py")
    (tmp_path / "vocab.py").write_text(stale)
    assert vocabgen.main(["--check"]) == 1
