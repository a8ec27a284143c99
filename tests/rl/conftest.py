"""Fixtures of the rl tests: the game rules come from the knowledge base, once per session."""

import os
import sys

import pytest

_ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
if _ROOT not in sys.path:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, _ROOT)


@pytest.fixture(scope="session")
def rules():
    import kbs

    return kbs.load().rules
