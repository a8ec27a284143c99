"""Renderers by name, registered as (module, attribute) and imported on first use (rdflib's plugin.py style).

    import explain
    explain.render(ex, "text")                      # text | markdown | json | html
    explain.plugin.register("csv", "mypkg.render_csv", "render")   # add one
    explain.plugin.names()                          # ['html', 'json', 'markdown', 'text', ...]

A renderer is a callable ``render(explanation, **options) -> str``. Packages can also offer
renderers through the ``kbs.explain.renderers`` entry-point group (``name = "module:attr"``);
those are looked up only when a name is not registered here, so start-up stays fast.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from importlib import import_module

from .errors import UnknownFormatError

ENTRY_POINT_GROUP = "kbs.explain.renderers"


@dataclass
class Plugin:
    name: str
    module_path: str
    attr: str
    _fn: Callable | None = None

    def get(self) -> Callable:
        if self._fn is None:
            self._fn = getattr(import_module(self.module_path), self.attr)
        return self._fn


_plugins: dict[str, Plugin] = {}
_entry_points_loaded = False


def register(name: str, module_path: str, attr: str = "render") -> None:
    """Register (or replace) the renderer `name` as `module_path.attr`."""
    _plugins[name] = Plugin(name, module_path, attr)


def _load_entry_points() -> None:
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True
    try:
        from importlib.metadata import entry_points

        for ep in entry_points(group=ENTRY_POINT_GROUP):
            if ep.name not in _plugins:
                mod, _, attr = ep.value.partition(":")
                register(ep.name, mod, attr or "render")
    except Exception:  # a broken third-party distribution must not break kbs explain
        pass


def names() -> list[str]:
    _load_entry_points()
    return sorted(_plugins)


def get(name: str) -> Callable:
    """The renderer registered as `name` (UnknownFormatError lists the known ones)."""
    if name not in _plugins:
        _load_entry_points()
    if name not in _plugins:
        raise UnknownFormatError(name, names())
    return _plugins[name].get()


def render(explanation, format: str = "text", **options) -> str:
    """Render an Explanation with the renderer registered as `format`."""
    return get(format)(explanation, **options)


register("text", "explain.renderers.text")
register("markdown", "explain.renderers.markdown")
register("json", "explain.renderers.json")
register("html", "explain.renderers.html")
