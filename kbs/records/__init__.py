"""The records layer: every training run recorded as RDF, stored, queried with SPARQL, repaired.

One concept per module, bottom to top (no module imports one above it):

    iris       the run namespace, run and file IRIs, RDF literals
    errors     StoreError, RecordError and their kinds, each with its exit code
    runlock    one writer a run: the lock its trainer (or a rebuild) holds, runs/NAME/train.lock
    guard      what a SPARQL text may do, decided before anything runs it
    journal    the compact episode journal the trainer writes (runs/NAME/journal/)
    sparql     query forms, results (table, CSV, TSV, JSON), deadlines
    base       RunStore, the interface of every store kind
    committer  formatted episodes to a store on a thread
    quads      episode -> quads (RunRecorder: the run:, st:, pu:, act: vocabulary)
    replay     a run's journal into its store (what opening a store commits)
    local      one run's embedded Oxigraph store (runs/NAME/store/)
    endpoint   a SPARQL 1.1 endpoint as a run store
    directory  a directory of runs, queried together
    stores     open_store / open_runs by target, export, rdflib
    recorder   the low-priority recorder process beside the trainer
    runs       check, rebuild, push and list recorded runs
    cli        the `kbs query` and `kbs runs` commands

    from kbs.records import RunRecorder, open_store, open_runs, export
"""

from __future__ import annotations

from .directory import open_runs
from .errors import (
    DamagedStoreError,
    EndpointUnavailableError,
    QuerySyntaxError,
    QueryTimeout,
    ReadOnlyError,
    RecordError,
    ServiceRefusedError,
    StoreError,
    UnknownRunError,
)
from .iris import RUN, RUN_DATA, file_iri, run_iri
from .quads import RunRecorder, vocabulary
from .recorder import RecorderProcess
from .sparql import PREFIXES, Result
from .stores import export, is_url, open_store, rdflib_dataset

__all__ = [
    "PREFIXES",
    "RUN",
    "RUN_DATA",
    "DamagedStoreError",
    "EndpointUnavailableError",
    "QuerySyntaxError",
    "QueryTimeout",
    "ReadOnlyError",
    "RecordError",
    "RecorderProcess",
    "Result",
    "RunRecorder",
    "ServiceRefusedError",
    "StoreError",
    "UnknownRunError",
    "export",
    "file_iri",
    "is_url",
    "open_runs",
    "open_store",
    "rdflib_dataset",
    "run_iri",
    "vocabulary",
]
