"""Results made once per object: what several stages ask of the same mesh object."""

from __future__ import annotations

import functools
import weakref


def once_per_object(fn):
    """``fn(obj, *args)`` made once per object (held weakly: forgotten with it) and positional
    arguments; its array result, or each array of a tuple result, made read-only, since every
    caller shares it. For objects that do not change once made (a mesh read from USD)."""
    made: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

    @functools.wraps(fn)
    def once(obj, *args):
        per_obj = made.setdefault(obj, {})
        got = per_obj.get(args)
        if got is None:
            got = fn(obj, *args)
            for a in got if isinstance(got, tuple) else (got,):
                a.setflags(write=False)  # shared by every caller
            per_obj[args] = got
        return got

    return once
