"""Grouping equal integer keys, by one ``argsort`` (numpy 2's ``np.unique`` with its
``return_inverse`` costs several sorts' time for the same answer)."""

from __future__ import annotations


def unique_keys(keys):
    """(distinct keys ascending (u,), one index of each in ``keys`` (u,), each key's
    position among them (n,) int64) of integer ``keys`` (n,): ``uniq[inverse] == keys``."""
    import numpy as np

    keys = np.asarray(keys)
    order = np.argsort(keys)
    ks = keys[order]
    new = np.empty(len(ks), bool)
    new[:1], new[1:] = True, ks[1:] != ks[:-1]
    inverse = np.empty(len(ks), np.int64)
    inverse[order] = np.cumsum(new) - 1
    return ks[new], order[new], inverse
