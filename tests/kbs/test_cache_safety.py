"""The compiled-rules cache is numpy tables + JSON read with allow_pickle=False: a planted pickle or a
damaged file is recompiled over, never executed."""

import pickle
import shutil
import warnings
import zipfile

import numpy as np
import pytest

import kbs
from kbs.compile import COMPILER_VERSION
from kbs.ontology import content_hash, find_files
from kbs.rules import CacheFormatError, load_rules
from tests.conftest import ONTOLOGIES


class Payload:
    """Unpickling this writes a marker file (what an attacker's cache entry would do)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('pwned')",))


def cache_file(cache_dir, suffix="npz"):
    digest = content_hash(find_files(ONTOLOGIES), salt=COMPILER_VERSION)
    return cache_dir / f"compiled-{digest}.{suffix}"


@pytest.fixture
def warm_cache(kb, tmp_path, monkeypatch):
    """A private cache dir holding the valid entry the session already compiled (no extra HermiT run)."""
    import os

    src = cache_file(__import__("pathlib").Path(os.environ["KBS_CACHE_DIR"]))
    assert src.exists(), "the session's kb fixture writes the cache"
    d = tmp_path / "cache"
    d.mkdir()
    shutil.copy(src, d / src.name)
    monkeypatch.setenv("KBS_CACHE_DIR", str(d))
    return d


def test_the_cache_is_not_a_pickle(warm_cache):
    f = cache_file(warm_cache)
    assert zipfile.is_zipfile(f)
    with np.load(f, allow_pickle=False) as z:  # every member is a plain array
        assert "meta" in z.files and all(z[k].dtype != object for k in z.files)
    assert kbs.load(ONTOLOGIES).from_cache


@pytest.mark.parametrize("kind", ["pickle", "npz-with-object-array", "old-pkl-name"])
def test_a_planted_pickle_in_the_cache_runs_nothing(warm_cache, tmp_path, kind):
    marker = tmp_path / "marker"
    blob = pickle.dumps(Payload(marker))
    pickle.loads(blob)  # the payload is live: loading it the old way writes the marker
    assert marker.exists()
    marker.unlink()
    target = cache_file(warm_cache)
    if kind == "pickle":
        target.write_bytes(blob)
    elif kind == "npz-with-object-array":
        np.savez(target, meta=np.array([Payload(marker)], dtype=object))
    else:  # the name the old code read: never opened now
        target.unlink()
        cache_file(warm_cache, "pkl").write_bytes(blob)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        kb = kbs.load(ONTOLOGIES)
    assert not marker.exists(), "loading the cache ran the planted pickle"
    assert not kb.from_cache and kb.rules.n_actions == 5  # recompiled with HermiT
    if kind != "old-pkl-name":
        assert any("ignored the compiled-rules cache" in str(w.message) for w in caught)
    # the planted file was replaced by a good entry: the next start is warm again
    assert kbs.load(ONTOLOGIES).from_cache and not marker.exists()


def test_a_damaged_or_foreign_cache_is_rebuilt(warm_cache):
    import dataclasses

    from kbs.rules import save_rules

    target = cache_file(warm_cache)
    good = target.read_bytes()
    for bad in (good[: len(good) // 2], b"\x93NUMPY garbage"):
        target.write_bytes(bad)
        with pytest.raises((CacheFormatError, OSError)):
            load_rules(target)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            assert not kbs.load(ONTOLOGIES).from_cache
        assert kbs.load(ONTOLOGIES).from_cache
    # a valid archive that holds other ontologies' rules is not trusted either
    rules = load_rules(target)
    save_rules(dataclasses.replace(rules, ontology_hash="0" * 64), target)
    with pytest.warns(UserWarning, match="other ontologies"):
        assert not kbs.load(ONTOLOGIES).from_cache
    assert load_rules(target).ontology_hash == rules.ontology_hash
