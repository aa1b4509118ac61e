"""The shape of a JSON text, measured before it is parsed: how deep it nests and how many items
its longest array or object holds.

Python's ``json`` parser recurses once per level, so a deep enough document ends in a
``RecursionError`` instead of an answer; and every item of a container costs a loop iteration
wherever the document is checked or stored. Measuring first lets a request be refused with the
limit it broke. The measurement is vectorised (numpy) and linear in the text's length: it
finds the brackets and commas outside strings and never builds the document.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_QUOTE = ord('"')
_BACKSLASH = ord("\\")
_COMMA = ord(",")


@dataclass(frozen=True, slots=True)
class JsonShape:
    """``depth``: the most arrays and objects nested in one another (0 for a bare number or
    string); ``longest``: the most items of any one array or object, counted as its commas + 1
    (so an empty container counts 1)."""

    depth: int
    longest: int


def measure_json(text: bytes) -> JsonShape:
    """The shape of ``text`` if it is JSON (for other text the numbers mean nothing, and the
    parser refuses it anyway)."""
    data = np.frombuffer(text, dtype=np.uint8)
    quote = data == _QUOTE
    backslash = data == _BACKSLASH
    if (quote[1:] & backslash[:-1]).any():  # else no quote can be escaped
        quote &= ~_after_odd_backslashes(backslash)
    # From an opening quote up to its closing one; a bracket or comma there is text.
    outside = ~np.logical_xor.accumulate(quote)
    opener = ((data == ord("[")) | (data == ord("{"))) & outside
    closer = ((data == ord("]")) | (data == ord("}"))) & outside
    comma = (data == _COMMA) & outside
    tokens = np.flatnonzero(opener | closer | comma)
    if tokens.size == 0:
        return JsonShape(depth=0, longest=0)
    is_opener = opener[tokens]
    is_comma = comma[tokens]
    # The level after each token: an opener's is the depth of the container it opens, a
    # comma's the depth of the container whose items it separates.
    level = np.cumsum(is_opener.astype(np.int32) - closer[tokens], dtype=np.int32)
    depth = max(int(level.max()), 0)
    # Each comma belongs to the latest container opened before it at its level: ordered by
    # level (stable, so by position within a level), the openers number the containers.
    items = is_opener | is_comma
    order = np.argsort(level[items], kind="stable")
    sorted_openers = is_opener[items][order]
    container = np.cumsum(sorted_openers) - 1
    owners = container[~sorted_openers]
    owners = owners[owners >= 0]  # a comma outside every container: not JSON
    longest = int(np.bincount(owners).max()) + 1 if owners.size else int(is_opener.any())
    return JsonShape(depth=depth, longest=longest)


def _after_odd_backslashes(backslash: np.ndarray) -> np.ndarray:
    """Where the run of backslashes just before a position is odd: a quote there is escaped."""
    index = np.arange(backslash.size, dtype=np.int32)
    last_other = np.maximum.accumulate(np.where(backslash, np.int32(-1), index))
    run_before = np.empty_like(index)
    run_before[0] = 0
    run_before[1:] = index[:-1] - last_other[:-1]
    return (run_before & 1).astype(bool)
