"""Where `rl` gets the game rules from: the knowledge base, unless the caller passes `rules`."""

from __future__ import annotations

from kbs.rules import Rules


def default_rules() -> Rules:
    """The compiled rules of the default ontologies: ``kbs.load().rules``."""
    import kbs

    return kbs.load().rules


def resolve_rules(rules: Rules | None) -> Rules:
    if rules is None:
        return default_rules()
    if not isinstance(rules, Rules):
        raise TypeError(f"rules must be a kbs.rules.Rules, got {type(rules).__name__}")
    return rules


def grid_shape(grid_size) -> tuple[int, int]:
    """`grid_size` as (H, W): an int N means N x N."""
    if isinstance(grid_size, (int,)) and not isinstance(grid_size, bool):
        shape = (int(grid_size), int(grid_size))
    else:
        try:
            h, w = grid_size
            shape = (int(h), int(w))
        except (TypeError, ValueError):
            raise ValueError(f"grid_size must be an int or a (rows, cols) pair, got {grid_size!r}") from None
    if shape[0] < 1 or shape[1] < 1:
        raise ValueError(f"grid must have at least one row and one column, got {shape}")
    return shape
