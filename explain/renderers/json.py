"""JSON: the explanation's data model as it is (`Explanation.to_dict()`), schema "kbs-explanation/1"."""

from __future__ import annotations

import json as _json


def render(ex, indent: int | None = 1, **_options) -> str:
    return _json.dumps(ex.to_dict(), indent=indent, ensure_ascii=False, allow_nan=False) + "\n"
