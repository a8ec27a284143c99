"""IRIs and RDF literals of recorded runs: the run namespace, run and file IRIs, literal formatting.

Our namespaces come from the generated closed vocabulary (kbs.vocab).
"""

from __future__ import annotations

import datetime as _dt
import os
from base64 import urlsafe_b64encode
from pathlib import Path
from urllib.parse import quote

import numpy as np

from kbs import vocab

# Our namespaces from the closed vocabularies (kbs.vocab, generated from the ontologies; plain
# strings, no rdflib import), and the W3C ones beside them.
ACT, PU, ST, RUN = vocab.ACT_IRI, vocab.PU_IRI, vocab.ST_IRI, vocab.RUN_IRI
RUN_DATA = "https://w3id.org/kbs/run/"  # the runs themselves: https://w3id.org/kbs/run/NAME
PROV, RDF, RDFS, XSD, OWL = vocab.PROV_IRI, vocab.RDF_IRI, vocab.RDFS_IRI, vocab.XSD_IRI, vocab.OWL_IRI
RDF_TYPE = f"<{RDF}type>"
RDFS_LABEL = f"<{RDFS}label>"
_INT = f"^^<{XSD}integer>"


_DBL = f"^^<{XSD}double>"


_BOOL = f"^^<{XSD}boolean>"


_TRUE, _FALSE = f'"true"{_BOOL}', f'"false"{_BOOL}'


ENTITY_SELF, ENTITY_PREY, ENTITY_OTHER, ENTITY_SALIENT, ENTITY_NEIGHBOUR, ENTITY_FREE = ENTITY_CLASSES = (
    "SelfLocation",
    "PreyLocation",
    "OtherPredatorLocation",
    "SalientCellLocation",
    "PreyNeighbourCellLocation",
    "FreeNeighbourCellLocation",
)


def run_iri(name: str) -> str:
    """The IRI of a run, which is also the name of the run's named graph."""
    return RUN_DATA + quote(str(name), safe="-._~")


def check_run_name(name: str) -> str:
    """`name` if it is a plain run directory name (`kbs.paths.check_name`: BadNameError/PathEscapeError, both ValueErrors)."""
    from kbs.paths import check_name

    return check_name(str(name), "run name")


def file_iri(sha256_hex: str) -> str:
    """An RFC 6920 named-information IRI for content with this SHA-256: ``ni:///sha-256;...``."""
    digest = bytes.fromhex(sha256_hex)
    return "ni:///sha-256;" + urlsafe_b64encode(digest).decode().rstrip("=")


def lit_str(s: str) -> str:
    s = str(s).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\r", "\\r")
    return f'"{s}"'


def lit_double(x: float) -> str:
    x = float(x)
    if x != x:
        return f'"NaN"{_DBL}'
    if x in (float("inf"), float("-inf")):
        return f'"{"-" if x < 0 else ""}INF"{_DBL}'
    return f'"{x!r}"{_DBL}'


def _dbl(v: float) -> str:
    """The xsd:double literal of one number, as `_dbl_strings` writes it."""
    return f'"{v:.9g}"{_DBL}' if v - v == 0.0 else lit_double(v)  # v - v: NaN for NaN and the infinities


def _dbl_strings(a: np.ndarray) -> list:
    """xsd:double literals of an array (float32 keeps 9 significant digits: it round-trips)."""
    a = np.asarray(a, dtype=np.float64)
    if a.size and np.isfinite(a).all():  # one C-level %-format for the whole array ("%.9g" is f"{v:.9g}")
        return ((f'"%.9g"{_DBL}\0' * a.size)[:-1] % tuple(a.ravel().tolist())).split("\0")
    return [lit_double(v) for v in a.ravel().tolist()]


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def file_time(path: str | os.PathLike) -> str:
    """When a journal file was written (its episode's end), as an xsd:dateTime string."""
    t = _dt.datetime.fromtimestamp(Path(path).stat().st_mtime, _dt.UTC)
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _dt_lit(s: str) -> str:
    return f'"{s}"^^<{XSD}dateTime>'
