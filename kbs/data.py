"""Where the files kbs ships live: the ontologies, the training presets and the example queries.

In a source checkout they are the top-level folders `ontologies/` and `examples/`; in an
installed wheel they are the packages `kbs._ontologies` and `kbs._presets` (pyproject.toml maps
the folders to those names), so `kbs train --config paper` works from any directory.
"""

from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent
_CHECKOUT = _PACKAGE.parent


def _shipped(package_dir: str, checkout_dir: str) -> Path:
    # data-only packages (no __init__.py) sit beside this module in a wheel
    local = _CHECKOUT / checkout_dir
    if local.is_dir() and not (_PACKAGE / package_dir).is_dir():  # a source checkout, or an editable install
        return local
    return _PACKAGE / package_dir


def shipped_ontology_dir() -> Path:
    """The ontologies that came with kbs (action.owl, state.owl, pursuit.owl, run.owl)."""
    return _shipped("_ontologies", "ontologies")


def presets_dir() -> Path:
    """The folder of the training presets (paper.toml, strong.toml) and queries/."""
    return _shipped("_presets", "examples")


def preset_names() -> list[str]:
    return sorted(p.stem for p in presets_dir().glob("*.toml"))


def preset_path(name: str) -> Path | None:
    """The preset file of that name (`paper` -> .../paper.toml), or None. A name is never a path."""
    if not name or "/" in name or "\\" in name or name.startswith(".") or name != name.strip():
        return None
    p = presets_dir() / f"{name}.toml"
    return p if p.is_file() else None


def queries_dir() -> Path:
    """The example SPARQL queries (`kbs query -f` accepts their names too)."""
    return presets_dir() / "queries"
