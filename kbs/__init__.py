"""kbs: an ontology-first knowledge-base system with a multi-agent deep-RL plugin.

import kbs
kb = kbs.load()                 # ontologies/ -> HermiT -> compiled tables (cached)
kb.rules.action_names           # ('up', 'down', 'left', 'right', 'stay')
kb.legal_actions((10, 10), predators, prey)   # (B, P, A) legal-action mask
kb.class_path("right")          # ['right', 'HorizontalMove', 'Move', 'Action']
"""

from .errors import (
    InconsistentOntologyError,
    KbsError,
    MissingTermError,
    OntologyError,
    OntologyImportError,
    OntologySyntaxError,
    ReasonerUnavailableError,
    WrongValueError,
)
from .kb import KnowledgeBase, cache_dir, load
from .rules import Rules

__all__ = [
    "load",
    "KnowledgeBase",
    "Rules",
    "cache_dir",
    "KbsError",
    "OntologyError",
    "OntologySyntaxError",
    "OntologyImportError",
    "InconsistentOntologyError",
    "MissingTermError",
    "WrongValueError",
    "ReasonerUnavailableError",
]
__version__ = "0.1.0"
