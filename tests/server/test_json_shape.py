"""Measuring a JSON text before parsing it: the depth and the longest container, found in the
text alone, match the parsed document's."""

from __future__ import annotations

import json
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from server.api.json_shape import JsonShape, measure_json
from tests.server.json_values import JSON_VALUES


def _shape_of(value: Any) -> JsonShape:
    """The shape of a parsed document, by recursion (the reference the measurement must match)."""
    if not isinstance(value, list | dict):
        return JsonShape(depth=0, longest=0)
    children = [_shape_of(item) for item in (value.values() if isinstance(value, dict) else value)]
    return JsonShape(
        depth=1 + max((child.depth for child in children), default=0),
        longest=max([max(len(value), 1), *(child.longest for child in children)]),
    )


@pytest.mark.parametrize(
    ("text", "depth", "longest"),
    [
        ("7", 0, 0),
        ('"[{,"', 0, 0),
        ("[]", 1, 1),
        ("[1, 2, 3]", 1, 3),
        ('{"a": [1, 2], "b": {"c": [[1, 2, 3, 4]]}}', 4, 4),
        # Brackets and commas inside strings are text, also after escaped quotes and backslashes.
        (r'["a,b,[", "\"[,", 1]', 1, 3),
        (r'["\\", [1, 2], "\\\"]]]"]', 2, 3),
        ("[[], [], []]", 2, 3),
        ("[" * 100_000 + "]" * 100_000, 100_000, 1),
    ],
)
def test_depth_and_longest_container_of_a_text(text: str, depth: int, longest: int) -> None:
    assert measure_json(text.encode()) == JsonShape(depth=depth, longest=longest)


def test_an_empty_body_has_no_shape() -> None:
    assert measure_json(b"") == JsonShape(depth=0, longest=0)


@given(
    document=JSON_VALUES
    | st.lists(st.text(alphabet='[]{},"\\ab', max_size=8), max_size=30)
    | st.dictionaries(st.text(alphabet='[]{}:,"\\', max_size=6), JSON_VALUES, max_size=6),
    indent=st.sampled_from([None, 1]),
)
def test_the_measurement_matches_the_parsed_document(document: Any, indent: int | None) -> None:
    text = json.dumps(document, indent=indent, ensure_ascii=False).encode()
    assert measure_json(text) == _shape_of(json.loads(text))
