"""The stage contract: what a stage declares, and what the runner gives it.

In the manner of luigi's ``requires()/output()`` and pyblish's plugins (docs/stages.md):
each stage module exports one :class:`Stage` that names the *products* it needs and
makes, the frozen dataclass of the options it reads, a version, whether it is cacheable,
and its ``run`` and ``describe`` functions. The runner (``pipeline.run``) plans from the
declarations alone, builds each stage's options from the run's by field name, passes the
products it needs in a dict and stores what it returns under the declared names. A stage
never imports the runner or another stage: data flows one way, through products.

``run(inputs, options, ctx)`` gets a :class:`Context`: the run's output
:class:`~stages.common.atomic.Transaction`, a content-addressed cache (:meth:`Context.cached`,
keyed on what the stage says its result depends on plus its name and version), and
``note`` / ``warn`` for the run summary. :class:`LocalContext` is a context without a
cache, for calling a stage on its own (tests, scripts).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from stages.common.atomic import Transaction


@dataclass(frozen=True)
class Codec:
    """How a cacheable result becomes named arrays plus JSON metadata, and back.

    ``encode(value) -> (arrays, meta)``; ``decode(arrays, meta) -> value`` raises
    ``ValueError`` when an entry does not have the shape the stage expects (the cache then
    treats it as a miss and rebuilds it).
    """

    encode: Callable[[Any], tuple[dict, dict]]
    decode: Callable[[dict, dict], Any]
    #: The decoder reads every array: the cache reads them all first, on every core.
    read_all: bool = False


class Context(Protocol):
    """What the runner lends a running stage."""

    tx: Transaction

    def cached(self, key: dict, compute: Callable[[], Any], codec: Codec, what: str = "") -> Any:
        """``compute()``'s result, from the cache when an entry with the same ``key`` (the
        content hashes of the inputs it depends on and its parameters; the stage's name and
        version are added) exists and verifies; computed once across processes otherwise."""

    def file_digest(self, path) -> str:
        """The content digest of an input file, for a cache key
        (:func:`stages.common.digest.file_digest`; the cache remembers it by the file's
        identity and times, so an unchanged file is not read again)."""

    def note(self, text: str) -> None:
        """A line for the run summary (``note: ...``)."""

    def warn(self, text: str) -> None:
        """A warning for the run summary (``warning: ...``), shown once."""

    def progress(self, items, desc: str):
        """``items`` wrapped in a progress bar when the run shows progress."""

    def reads(self, *paths) -> None:
        """Say which files the stage read: no output of the run may replace one of them."""


def _no_detail(made: dict, options) -> str:
    return ""


@dataclass(frozen=True)
class Stage:
    """One stage's declaration.

    Attributes
    ----------
    name
        The stage line's name (``[bake       ] ran ...``).
    needs, makes
        Product names (docs/stages.md lists them). Each product is made by exactly one
        stage; a stage runs when a requested product depends on what it makes.
    may_need
        Products it uses only under some options: ``{product: wanted(run options) -> bool}``
        (the write stage wants ``dome_sh`` only for ``--method sh``); the predicate reads the
        *run's* options, so a stage can follow an option another stage declares without
        declaring it. Unwanted ones are not made for it and its inputs hold None for them.
    options
        A frozen dataclass; each field is read from the run's options of the same name.
    run
        ``run(inputs: dict, options, ctx: Context) -> dict`` of the products it makes.
    describe
        ``describe(made: dict, options) -> str``: the bracket text of the stage line.
    version
        Bump when the numbers it makes change: it is part of every cache key.
    cacheable
        It calls ``ctx.cached``; its stage line says ``cached`` when every entry hit.
    decline
        ``decline(inputs, options) -> reason | None``: a stage the plan needs may find at
        run time that there is nothing to do ("--occlusion none"); its products are then
        None and its line says ``skipped`` with the reason.
    destinations
        ``destinations(options) -> list[Path]``: the files it will write, checked against
        every input and for writability before any stage runs.
    absent
        Why the products would not have been asked for (``--write-maps DIR not given``).
    summary
        One line for ``--dry-run`` and the docs.
    cache_unit
        (noun, what its key holds) for the stage line: ``cached: 2 map(s) with the same
        texels, method, size and code version``.
    """

    name: str
    needs: tuple[str, ...]
    makes: tuple[str, ...]
    options: type
    run: Callable[[dict, Any, Context], dict]
    may_need: dict = field(default_factory=dict)
    describe: Callable[[dict, Any], str] = _no_detail
    version: int = 1
    cacheable: bool = False
    decline: Callable[[dict, Any], str | None] | None = None
    destinations: Callable[[Any], list] | None = None
    absent: str = "not requested"
    summary: str = ""
    cache_unit: tuple[str, str] = ("entry", "inputs, parameters")

    def needs_for(self, options) -> tuple[str, ...]:
        """The products it needs under ``options`` (the run's options, or None for the
        static plan: only :attr:`needs`)."""
        if options is None:
            return self.needs
        return self.needs + tuple(p for p, wanted in self.may_need.items() if wanted(options))

    def options_from(self, source) -> Any:
        """This stage's options, each field read from ``source`` (the run's options) by name."""
        return self.options(**{f.name: getattr(source, f.name) for f in dataclasses.fields(self.options)})


@dataclass
class LocalContext:
    """A :class:`Context` with no cache: for running one stage on its own."""

    tx: Transaction = field(default_factory=Transaction)
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def cached(self, key: dict, compute: Callable[[], Any], codec: Codec, what: str = "") -> Any:
        return compute()

    def file_digest(self, path) -> str:
        from stages.common.digest import file_digest

        return file_digest(path)

    def note(self, text: str) -> None:
        self.notes.append(text)

    def warn(self, text: str) -> None:
        if text not in self.warnings:
            self.warnings.append(text)

    def progress(self, items, desc: str):
        return items

    def reads(self, *paths) -> None:
        pass
