"""One registry per kind of thing (bake methods, dome layouts, stages' products, ...).

In the manner of colour-science's ``*_METHODS`` mappings: a read-only mapping from name to
entry, whose lookup of an unknown name lists the valid ones. Entries may name their
implementation lazily (``"stages.envmap.bake.fft:bake_fft"``) so that the CLI can build its
``choices=`` from a registry without importing numpy.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import Any

from stages.common.errors import IblError


class Registry(Mapping):
    """Named entries of one ``kind``, in declaration order.

    >>> r = Registry("colour", {"red": 1, "green": 2})
    >>> r.names
    ('red', 'green')
    >>> r.lookup("blue")
    Traceback (most recent call last):
    ...
    stages.common.errors.IblError: unknown colour 'blue'; valid: red, green
    """

    def __init__(self, kind: str, entries: dict[str, Any]):
        self.kind = kind
        self._entries = dict(entries)

    def __getitem__(self, name: str) -> Any:
        return self._entries[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._entries)

    def lookup(self, name: str) -> Any:
        """The entry called ``name``; an IblError listing the valid names otherwise."""
        try:
            return self._entries[name]
        except KeyError:
            raise IblError(f"unknown {self.kind} {name!r}; valid: {', '.join(self._entries)}") from None


def resolve(ref: str | Callable) -> Callable:
    """A ``"package.module:attribute"`` reference imported on first use (or a callable as is)."""
    if callable(ref):
        return ref
    import importlib

    module, _, attr = ref.partition(":")
    return getattr(importlib.import_module(module), attr)
