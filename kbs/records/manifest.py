"""Which table files an on-disk store needs: the live SST files its RocksDB MANIFEST lists.

RocksDB opens a store without looking at every table file, so a deleted ``.sst`` goes unnoticed
until a query reads it (and Oxigraph's evaluation of a query over a missing file was seen to grow
to tens of GB before it failed). `live_table_files` reads the MANIFEST, a RocksDB log of version
edits, and returns each live table file with the size the MANIFEST recorded; `kbs.records.local`
refuses a store whose live files are missing or of another size. Only the parts of the format that
name table files are interpreted; a tag this reader does not know (a RocksDB release newer than
the one this was written against, 0.5's) makes it return None: the check is then skipped, never
failed.

Format (RocksDB ``db/log_format.h``, ``db/version_edit.{h,cc}``): 32 KB blocks of records, each
with a 7-byte header (crc32c, length, type: full, first, middle, last; 11 bytes for the recyclable
types); a record is a version edit, a sequence of varint tags each followed by its fields.
"""

from __future__ import annotations

import struct
from pathlib import Path

_BLOCK = 32768
_HEADER, _RECYCLABLE_HEADER = 7, 11
_FULL, _FIRST, _MIDDLE, _LAST = 1, 2, 3, 4
# version edit tags
_VARINT_FIELDS = {2, 3, 4, 9, 10, 200, 203, 300}  # log/next-file numbers, sequence, column family, atomic group
_SLICE_FIELDS = {1, 201}  # comparator name, column family added
_DROP_CF, _COMPACT_CURSOR, _DELETED_FILE, _NEW_FILE4 = 202, 5, 6, 103
_SAFE_TO_IGNORE = 1 << 13  # tags from later releases that carry a length-prefixed value
_TERMINATE = 1  # the end of a new file's custom fields


class _Malformed(Exception):
    pass


def _varint(b: bytes, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        if i >= len(b) or shift > 63:
            raise _Malformed
        c = b[i]
        i += 1
        value |= (c & 0x7F) << shift
        if c < 0x80:
            return value, i
        shift += 7


def _slice(b: bytes, i: int) -> int:
    n, i = _varint(b, i)
    if i + n > len(b):
        raise _Malformed
    return i + n


def _records(data: bytes):
    i, pending = 0, b""
    while i + _HEADER <= len(data):
        left = _BLOCK - i % _BLOCK
        if left < _HEADER:  # a block's tail too short for a header is padding
            i += left
            continue
        length, kind = struct.unpack_from("<HB", data, i + 4)
        if kind == 0 and length == 0:  # preallocated zeros: the rest of the block
            i += left
            continue
        header = _RECYCLABLE_HEADER if kind > _LAST else _HEADER
        kind = kind - _LAST if kind > _LAST else kind
        payload = data[i + header : i + header + length]
        if len(payload) != length or kind not in (_FULL, _FIRST, _MIDDLE, _LAST):
            raise _Malformed
        i += header + length
        if kind == _FULL:
            yield payload
        elif kind == _FIRST:
            pending = payload
        elif kind == _MIDDLE:
            pending += payload
        else:
            yield pending + payload
            pending = b""


def live_table_files(manifest: str | Path) -> dict[str, int] | None:
    """{file name: size in bytes} of every live table file the MANIFEST lists, or None when it holds
    something this reader does not understand (or cannot be read)."""
    try:
        data = Path(manifest).read_bytes()
    except OSError:
        return None
    live: dict[tuple[int, int], int] = {}  # (level, file number) -> size
    try:
        for edit in _records(data):
            i = 0
            while i < len(edit):
                tag, i = _varint(edit, i)
                if tag in _VARINT_FIELDS:
                    _, i = _varint(edit, i)
                elif tag in _SLICE_FIELDS:
                    i = _slice(edit, i)
                elif tag == _DROP_CF:
                    pass
                elif tag == _COMPACT_CURSOR:
                    _, i = _varint(edit, i)
                    i = _slice(edit, i)
                elif tag == _DELETED_FILE:
                    level, i = _varint(edit, i)
                    number, i = _varint(edit, i)
                    live.pop((level, number), None)
                elif tag == _NEW_FILE4:
                    level, i = _varint(edit, i)
                    number, i = _varint(edit, i)
                    size, i = _varint(edit, i)
                    i = _slice(edit, i)  # smallest key
                    i = _slice(edit, i)  # largest key
                    _, i = _varint(edit, i)  # smallest sequence number
                    _, i = _varint(edit, i)  # largest sequence number
                    while True:
                        field, i = _varint(edit, i)
                        if field == _TERMINATE:
                            break
                        i = _slice(edit, i)
                    live[(level, number)] = size
                elif tag & _SAFE_TO_IGNORE:
                    i = _slice(edit, i)
                else:
                    raise _Malformed
    except (_Malformed, struct.error):
        return None
    return {f"{number:06d}.sst": size for (_, number), size in live.items()}


def missing_table_files(store_dir: str | Path, manifest: str | Path) -> list[str] | None:
    """The live table files of ``manifest`` that are missing from ``store_dir`` or of another size than
    the MANIFEST recorded, each as "NAME (missing)" or "NAME (N of M bytes)"; None when the MANIFEST
    cannot be read. A file the MANIFEST dropped meanwhile (a writer's compaction) is not reported:
    the MANIFEST is read again before answering."""
    store_dir = Path(store_dir)

    def problems(live: dict[str, int]) -> dict[str, str]:
        out = {}
        for name, size in live.items():
            try:
                have = (store_dir / name).stat().st_size
            except FileNotFoundError:
                out[name] = f"{name} (missing)"
                continue
            except OSError:
                continue
            if have != size:
                out[name] = f"{name} ({have:,} of {size:,} bytes)"
        return out

    live = live_table_files(manifest)
    if live is None:
        return None
    found = problems(live)
    if found:  # a live writer may have compacted those files away since: ask the MANIFEST again
        again = live_table_files(manifest)
        if again is None:
            return None
        found = {k: v for k, v in problems(again).items() if k in found}
    return sorted(found.values())
