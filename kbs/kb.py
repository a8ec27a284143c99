"""`kbs.load()`: the knowledge base an agent talks to.

A cold load parses the ontology files with owlready2, runs HermiT once and compiles the
result into `Rules`; the compiled result is cached by the files' content hash, so a warm load
reads one ``.npz`` (numpy tables + JSON, no pickle: `kbs.rules.load_rules`) and never starts
Java or imports owlready2. A damaged or foreign cache file is ignored (with a warning) and
rebuilt; nothing in it is ever executed.
"""

from __future__ import annotations

import os
import tempfile
import warnings
from pathlib import Path

import numpy as np

from . import inquiry
from .ontology import content_hash, find_files
from .rules import CacheFormatError, Rules, load_rules, save_rules


def cache_dir() -> Path:
    """$KBS_CACHE_DIR, else $XDG_CACHE_HOME/kbs, else ~/.cache/kbs."""
    env = os.environ.get("KBS_CACHE_DIR")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "kbs"


class KnowledgeBase:
    """The compiled rules of the game plus the inquiry interface over them."""

    def __init__(self, rules: Rules, files: list[Path], *, from_cache: bool):
        self.rules = rules
        self.files = files
        self.from_cache = from_cache
        self._world = None

    def __repr__(self) -> str:
        r = self.rules
        return (
            f"KnowledgeBase(actions={list(r.action_names)}, neighbourhood={r.neighbourhood}, "
            f"step_limit={r.step_limit}, hash={r.ontology_hash[:12]}, from_cache={self.from_cache})"
        )

    # ---- the inquiry interface (batched; no reasoner)
    def legal_actions(self, shape, predators, prey=None, prey_alive=None) -> np.ndarray:
        """(B, P, A) bool legal-action mask of every predator in every grid."""
        return inquiry.legal_action_mask(self.rules, shape, predators, prey, prey_alive)

    def conflict_free_cells(self, shape, predators, prey=None, prey_alive=None) -> np.ndarray:
        """(B, P, H, W) bool: cells each predator may stand on without conflict."""
        return inquiry.conflict_free_cells(self.rules, shape, predators, prey, prey_alive)

    def shortest_path(self, shape, predators, prey, agent: int, target, prey_alive=None):
        """Shortest conflict-free path (list of cells) of one predator to a target cell, or None."""
        return inquiry.shortest_path(self.rules, shape, predators, prey, agent, target, prey_alive)

    def class_path(self, term: str) -> list[str]:
        """``['right', 'HorizontalMove', 'Move', 'Action']``"""
        return inquiry.class_path(self.rules, term)

    # ---- the reasoner, on demand
    def world(self):
        """The reasoned owlready2 world (loaded on first use; costs a HermiT run)."""
        if self._world is None:
            from .ontology import load_world, precheck, reason

            self._world = load_world(self.files)
            precheck(self._world)
            reason(self._world)
        return self._world

    def verify(self, states, shape=None, engines=None):
        """Ask HermiT about concrete states (`kbs.verify.State`) and compare with the compiled game.

        Returns a `kbs.verify.Report`: HermiT's verdicts, what was checked and what not (and
        why), and one line per disagreement (`report.ok` when there is none); see
        `kbs.verify.compare`. `engines` (default: the registered ones, `kbs.verify.registered_engines`,
        e.g. rl's game core) are the implementations of the game held against HermiT besides
        kbs.inquiry; their steps give the conflict outcomes and reward components.
        """
        from .verify import compare, registered_engines

        return compare(self, list(states), engines=registered_engines() if engines is None else engines)


def compile_files(files: list[Path], digest: str) -> Rules:
    from .compile import compile_world
    from .ontology import load_world, precheck, reason

    world = load_world(files)
    precheck(world)  # the causes HermiT would only call "inconsistent", named with file and line
    reason(world)
    return compile_world(world, ontology_hash=digest, files=tuple(str(f) for f in files))


def load(path: str | os.PathLike | None = None, *, cache: bool = True) -> KnowledgeBase:
    """Load the ontologies at `path` (default: ./ontologies or the shipped ones), reason, compile.

    Raises `kbs.OntologyError` (with file, line and term) on a bad ontology and
    `kbs.ReasonerUnavailableError` when HermiT cannot run.
    """
    from .compile import COMPILER_VERSION

    files = find_files(path)
    digest = content_hash(files, salt=COMPILER_VERSION)
    target = cache_dir() / f"compiled-{digest}.npz"
    if cache and target.exists():
        try:
            rules = load_rules(target)  # allow_pickle=False: a planted pickle is refused, never run
            if rules.ontology_hash != digest:
                raise CacheFormatError(f"it holds the rules of other ontologies ({rules.ontology_hash[:12]})")
            return KnowledgeBase(rules, files, from_cache=True)
        except (CacheFormatError, OSError) as e:  # damaged or foreign: recompiled and overwritten, not trusted
            warnings.warn(f"kbs: ignored the compiled-rules cache {target} ({e}); recompiling it", stacklevel=2)
    rules = compile_files(files, digest)
    if cache:
        tmp = None
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=target.parent, suffix=".tmp")
            os.close(fd)
            save_rules(rules, tmp)
            os.replace(tmp, target)  # atomic: a concurrent reader never sees half a file
        except OSError:
            if tmp and os.path.exists(tmp):
                os.unlink(tmp)
            # a read-only cache directory only costs a recompile next time
    return KnowledgeBase(rules, files, from_cache=False)
