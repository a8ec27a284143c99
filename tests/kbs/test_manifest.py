"""kbs.records.manifest: the live table files of a real on-disk Oxigraph (RocksDB) store, read from its
MANIFEST; every one deleted or cut short is reported, and a MANIFEST this reader does not understand
gives None (the check skipped, never a false alarm)."""

import pyoxigraph as ox
import pytest

from kbs.records.errors import DamagedStoreError
from kbs.records.local import check_store_files
from kbs.records.manifest import live_table_files, missing_table_files


@pytest.fixture()
def store(tmp_path):
    """A store of several bulk loads (each writes table files of its own), closed."""
    d = tmp_path / "run" / "store"
    d.parent.mkdir()
    st = ox.Store(str(d))
    for k in range(4):
        data = "".join(f'<http://e/{k}/{i}> <http://e/p{i % 7}> "{i}" .\n' for i in range(3000)).encode()
        st.bulk_load(data, format=ox.RdfFormat.N_TRIPLES)
    st.flush()
    del st
    return d


def _manifest(d):
    return d / (d / "CURRENT").read_text().strip()


def test_the_live_files_are_the_stores_table_files(store):
    live = live_table_files(_manifest(store))
    assert live and len(live) >= 4
    for name, size in live.items():
        assert (store / name).stat().st_size == size
    assert missing_table_files(store, _manifest(store)) == []
    check_store_files(store)  # a sound store passes
    assert len(ox.Store.read_only(str(store))) == 4 * 3000  # and the files are the ones it reads


def test_each_table_file_deleted_or_cut_short_is_named(store, tmp_path):
    live = live_table_files(_manifest(store))
    for name, size in sorted(live.items()):
        f = store / name
        data = f.read_bytes()
        f.unlink()
        assert missing_table_files(store, _manifest(store)) == [f"{name} (missing)"]
        with pytest.raises(DamagedStoreError, match=rf"lacks table files its MANIFEST-\d+ lists: {name} \(missing\)"):
            check_store_files(store)
        f.write_bytes(data[: size // 2])
        assert missing_table_files(store, _manifest(store)) == [f"{name} ({size // 2:,} of {size:,} bytes)"]
        f.write_bytes(data)
    assert missing_table_files(store, _manifest(store)) == []


def test_a_manifest_it_cannot_read_skips_the_check(store):
    m = _manifest(store)
    good = m.read_bytes()
    m.write_bytes(good[:7] + b"\xff" * 40 + good[47:])  # a record's tags garbled
    assert live_table_files(m) is None and missing_table_files(store, m) is None
    m.write_bytes(good[: len(good) // 3])  # cut inside a record
    assert live_table_files(m) is None
    assert live_table_files(store / "MANIFEST-999999") is None
