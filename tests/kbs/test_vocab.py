import pytest

from kbs import vocabgen
from kbs.vocab import ACT, PU, ST


def test_vocab_module_matches_the_ontologies():
    assert vocabgen.main(["--check"]) == 0


def test_closed_namespaces_refuse_unknown_terms():
    assert str(ACT.right) == "https://w3id.org/kbs/action#right"
    assert str(ST.ConflictCell).endswith("state#ConflictCell") and str(PU.CapturedPrey).endswith("#CapturedPrey")
    with pytest.raises(AttributeError):
        ACT.rigth  # noqa: B018


def test_drift_is_detected(tmp_path, monkeypatch):
    from tests.conftest import ONTOLOGIES

    stale = vocabgen.render(ONTOLOGIES).replace('        "right",\n', "")
    monkeypatch.setattr(vocabgen, "TARGET", tmp_path / "vocab.py")
    (tmp_path / "vocab.py").write_text(stale)
    assert vocabgen.main(["--check"]) == 1
