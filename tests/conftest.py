"""Shared test setup: a private compile cache, so the suite exercises a cold compile once."""

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import pytest

os.environ["KBS_CACHE_DIR"] = tempfile.mkdtemp(prefix="kbs-test-cache-")
atexit.register(shutil.rmtree, os.environ["KBS_CACHE_DIR"], ignore_errors=True)
os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parent.parent
ONTOLOGIES = REPO / "ontologies"


@pytest.fixture(scope="session")
def kb():
    import kbs

    return kbs.load(ONTOLOGIES)


@pytest.fixture(scope="session")
def rules(kb):
    return kb.rules
