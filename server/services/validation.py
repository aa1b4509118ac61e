"""Checks shared by the API schemas, the services and the CLI.

Both backends must be able to store whatever passes: PostgreSQL refuses NUL characters in text
and JSONB and, like strict JSON, has no NaN or Infinity; neither backend can encode a lone UTF-16
surrogate (which ``json.loads`` lets through from a ``"\\ud800"`` escape).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

from control_core.errors import ParameterError

# Deeper documents are not data a station produces; the limit keeps recursion bounded.
MAX_JSON_DEPTH = 32


def storable_text(value: str) -> str:
    """``value`` unchanged if every backend can store it, else :class:`ValueError`."""
    if "\x00" in value:
        raise ValueError("must not contain NUL characters")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("must be valid Unicode text (no lone surrogates)") from None
    return value


def is_storable_text(value: str) -> bool:
    """Whether :func:`storable_text` accepts ``value``."""
    try:
        storable_text(value)
    except ValueError:
        return False
    return True


def storable_json(value: Any, depth: int = 0) -> Any:
    """``value`` unchanged if it is a JSON document every backend can store.

    Numbers must be finite, strings (keys too) storable, nesting at most :data:`MAX_JSON_DEPTH`.
    """
    if depth > MAX_JSON_DEPTH:
        raise ValueError(f"nested deeper than {MAX_JSON_DEPTH} levels")
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"numbers must be finite, got {value}")
    if isinstance(value, str):
        storable_text(value)
    elif isinstance(value, dict):
        for key, item in value.items():
            storable_text(key)
            storable_json(item, depth + 1)
    elif isinstance(value, list):
        for item in value:
            storable_json(item, depth + 1)
    return value


def error_location(error: Mapping[str, Any]) -> tuple[int | str, ...]:
    """Where a pydantic error is; for a discriminated union's unknown or missing tag, down to
    the discriminating field (``phases.0.kind``, not just ``phases.0``)."""
    location = tuple(error["loc"])
    if error["type"] in ("union_tag_invalid", "union_tag_not_found"):
        discriminator = str(error.get("ctx", {}).get("discriminator", "")).strip("'")
        if discriminator.isidentifier():
            location += (discriminator,)
    return location


@contextmanager
def field_prefix(prefix: str) -> Iterator[None]:
    """Re-raise a :class:`ParameterError` from a nested object with its full dotted path
    (``parameters.Km_J``), so that the API can point at the field inside the request body."""
    try:
        yield
    except ParameterError as error:
        raise ParameterError(f"{prefix}.{error.field}", error.reason) from None
