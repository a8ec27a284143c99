import shutil
from pathlib import Path

import pytest

from tests.conftest import ONTOLOGIES


def protege_edit(dest: Path, edit) -> Path:
    """Edit the ontologies the way Protégé does: load all files, change them, save each as RDF/XML.

    `edit(world, ns)` gets the owlready2 world and a dict {"act", "st", "pu"} of the ontologies.
    """
    from kbs.ontology import ACT, PU, ST, find_files, load_world

    dest.mkdir(parents=True, exist_ok=True)
    for f in find_files(ONTOLOGIES):
        shutil.copy(f, dest / f.name)
    world = load_world(find_files(dest))
    ns = {"act": world.get_ontology(ACT), "st": world.get_ontology(ST), "pu": world.get_ontology(PU)}
    edit(world, ns)
    for key, fname in (("act", "action.owl"), ("st", "state.owl"), ("pu", "pursuit.owl")):
        ns[key].save(file=str(dest / fname), format="rdfxml")
    return dest


@pytest.fixture
def onto_copy(tmp_path):
    dest = tmp_path / "ontologies"
    dest.mkdir()
    for f in ONTOLOGIES.glob("*.owl"):
        shutil.copy(f, dest / f.name)
    return dest
