"""Reading the files a researcher hands the simulation studies: parameter sets and references.

Every problem is reported as one :class:`InputError` naming the file, the line and the field,
so the command can print it and stop before anything is written.
"""

from __future__ import annotations

import csv
import json
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from control_core.errors import ParameterError
from control_core.parameters import PRESETS, ParameterSet, parameter_set_from_mapping
from control_core.plausible_ranges import check_plausible_parameter_set
from devices.simulated import SubjectConfig, list_presets, load_subject_config
from server.input_error import InputError


def load_parameter_set(name_or_path: str) -> ParameterSet:
    """A named preset (``table-1a``, ``table-1b``) or a JSON file of named fields, within the
    plausible ranges of an arm (control_core.plausible_ranges, as the station's API checks)."""
    if name_or_path in PRESETS:
        return PRESETS[name_or_path]
    path = Path(name_or_path)
    if path.suffix.lower() != ".json" and not path.exists():
        presets = ", ".join(sorted(PRESETS))
        raise InputError(path, f"no such preset or file (presets: {presets})")
    text = _read_text(path)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise InputError(path, f"not valid JSON: {error.msg}", line=error.lineno) from None
    try:
        return check_plausible_parameter_set(parameter_set_from_mapping(data))
    except ParameterError as error:
        raise InputError(
            path, error.reason, line=_line_of_key(text, error.field), field=error.field
        ) from None


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(path, f"cannot read the file: {error}") from None


def _line_of_key(text: str, key: str) -> int | None:
    """The line on which a JSON key first appears, to point the user at it."""
    needle = json.dumps(key)
    for number, line in enumerate(text.splitlines(), start=1):
        if needle in line:
            return number
    return None


@dataclass(frozen=True, slots=True)
class ColumnRule:
    """What a reference column must satisfy beyond being a finite number."""

    name: str
    minimum: float = -math.inf
    maximum: float = math.inf
    open_interval: bool = False
    """Exclude the bounds themselves (an angle strictly inside ]theta_max2, theta_max1[)."""

    def check(self, value: float) -> str | None:
        if self.open_interval and not self.minimum < value < self.maximum:
            return f"must lie strictly between {self.minimum:g} and {self.maximum:g}, got {value:g}"
        if not self.minimum <= value <= self.maximum:
            return f"must lie within {self.minimum:g} .. {self.maximum:g}, got {value:g}"
        return None


def read_reference_csv(
    path: Path | str, rules: Sequence[ColumnRule]
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Read a reference CSV with a header ``t,<columns>``; t strictly increasing, values finite.

    Returns t and one array per column. Unknown and missing columns are errors, as are empty
    files, non-numeric, NaN or infinite values, values out of range and non-increasing t.
    """
    path = Path(path)
    text = _read_text(path)
    expected = ["t", *(rule.name for rule in rules)]
    reader = csv.reader(text.splitlines())
    header = next(reader, None)
    if header is None:
        raise InputError(path, f"empty file; expected a header line '{','.join(expected)}'", line=1)
    header = [name.strip() for name in header]
    for name in header:
        if name not in expected:
            raise InputError(
                path, f"unknown column; expected {', '.join(expected)}", line=1, field=name
            )
    for name in expected:
        if name not in header:
            raise InputError(path, "missing column", line=1, field=name)
    if len(set(header)) != len(header):
        duplicate = next(name for name in header if header.count(name) > 1)
        raise InputError(path, "column given twice", line=1, field=duplicate)

    checks = {rule.name: rule for rule in rules}
    values: dict[str, list[float]] = {name: [] for name in expected}
    for line_number, row in enumerate(reader, start=2):
        if not row or all(not cell.strip() for cell in row):
            continue
        if len(row) != len(header):
            raise InputError(
                path, f"expected {len(header)} values, got {len(row)}", line=line_number
            )
        for name, cell in zip(header, row, strict=True):
            value = _parse_number(path, line_number, name, cell)
            rule = checks.get(name)
            problem = rule.check(value) if rule else None
            if problem:
                raise InputError(path, problem, line=line_number, field=name)
            if name == "t" and values["t"] and value <= values["t"][-1]:
                raise InputError(
                    path,
                    f"time must increase strictly, got {value:g} after {values['t'][-1]:g}",
                    line=line_number,
                    field="t",
                )
            values[name].append(value)
    if not values["t"]:
        raise InputError(path, "no data rows after the header", line=2)
    t = np.asarray(values.pop("t"))
    return t, {name: np.asarray(column) for name, column in values.items()}


def _parse_number(path: Path, line: int, field: str, cell: str) -> float:
    try:
        value = float(cell)
    except ValueError:
        raise InputError(path, f"not a number: {cell.strip()!r}", line=line, field=field) from None
    if not math.isfinite(value):
        raise InputError(path, f"must be finite, got {cell.strip()}", line=line, field=field)
    return value


def load_subject(name_or_path: str) -> SubjectConfig:
    """A virtual-subject preset or a TOML/JSON file merged over the ``nominal`` preset."""
    try:
        return load_subject_config(name_or_path)
    except ParameterError as error:
        names = ", ".join(name for name, _ in list_presets())
        if error.field == "preset" and not Path(name_or_path).exists():
            raise InputError(name_or_path, f"no such preset or file (presets: {names})") from None
        raise InputError(name_or_path, error.reason, field=error.field) from None


def read_protocol(path: Path) -> dict[str, Any]:
    """A protocol file (JSON or TOML); validated later against the subject's model."""
    text = _read_text(path)
    if path.suffix.lower() == ".toml":
        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError as error:
            raise InputError(path, f"not valid TOML: {error}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise InputError(path, f"not valid JSON: {error.msg}", line=error.lineno) from None
    if not isinstance(data, dict):
        raise InputError(path, "a protocol is an object with a 'phases' list", line=1)
    return data
