"""EDF+ (16-bit) and BDF+ (24-bit) export of a session's per-tick eEMG and control signals.

The tick records hold no raw eEMG samples (the 144-sample frames are recorded apart, in
``emg_chunks``, and exported at 4 kHz by :mod:`server.export.emg_edf`), so the signals here
are per-tick ones at the tick rate 1/Ta ≈ 27.8 Hz: λ̂ and the eEMG
features of both muscles, the λ references, the stimulation charge and the joint angle
(:data:`DEFAULT_SIGNALS`; any recorded field can be chosen). Files are EDF+C / BDF+C
(continuous) with an annotation signal holding the session's events and phase changes.

References (section numbers of the specifications at edfplus.info):

* EDF: Kemp et al., Electroenceph. Clin. Neurophysiol. 82 (1992) 391-393, "specs/edf.html":
  the header record (256 bytes, then 256 per signal), ASCII fields, data records of
  little-endian 16-bit two's complement samples.
* EDF+: Kemp & Olivan, Clin. Neurophysiol. 114 (2003) 1755-1761, "specs/edfplus.html":
  §2.1.3 patient / recording identification and the "EDF+C" reserved field; §2.2.1 the
  "EDF Annotations" signal; §2.2.2 TAL syntax; §2.2.4 time-keeping TAL in every data record.
* BDF+: BioSemi's 24-bit EDF variant ("specs/bdfplus.html"): version byte 255 + "BIOSEMI",
  3-byte samples, "BDF+C" and "BDF Annotations" in place of their EDF+ names.

Mapping physical → digital: the physical range of a signal is its finite data range widened
by one digital step below, so the digital minimum is free to mark a tick without data (a lost
tick, or the padding of the last data record, which an annotation marks); the quantisation
error is at most one digital step.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

from control_core.pipeline import PHASE_CODES
from control_core.signals import SAMPLE_PERIOD_S
from server.export.data import Columns, ExportEvent, SessionMetadata, check_columns

DEFAULT_SIGNALS = (
    "lambda_hat1",
    "lambda_hat2",
    "feature1",
    "feature2",
    "r_lambda1",
    "r_lambda2",
    "charge_nC1",
    "charge_nC2",
    "theta",
    "theta_ref",
)
"""Per muscle λ̂, eEMG feature, λ reference and stimulation charge; the angle and its reference."""

HEADER_BYTES = 256
"""EDF §header: the fixed part of the header record, and each signal's part (ns × 256)."""

FIXED_FIELDS = (
    ("version", 8),
    ("patient", 80),
    ("recording", 80),
    ("startdate", 8),
    ("starttime", 8),
    ("header_bytes", 8),
    ("reserved", 44),
    ("records", 8),
    ("record_duration", 8),
    ("signals", 4),
)
"""EDF §header: the fixed fields and their widths in bytes (they sum to 256)."""

SIGNAL_FIELDS = (
    ("label", 16),
    ("transducer", 80),
    ("dimension", 8),
    ("physical_min", 8),
    ("physical_max", 8),
    ("digital_min", 8),
    ("digital_max", 8),
    ("prefiltering", 80),
    ("samples", 8),
    ("reserved", 32),
)
"""EDF §header: the per-signal fields (each stored for all signals in turn, 256 bytes each)."""


@dataclass(frozen=True, slots=True)
class Variant:
    """What differs between EDF+ and BDF+."""

    version: bytes
    reserved: str
    annotation_label: str
    sample_bytes: int
    digital_min: int
    digital_max: int


EDF_PLUS = Variant(b"0       ", "EDF+C", "EDF Annotations", 2, -32768, 32767)
"""EDF: version "0", 16-bit samples; EDF+ §2.1.3: "EDF+C", §2.2.1: "EDF Annotations"."""
BDF_PLUS = Variant(b"\xffBIOSEMI", "BDF+C", "BDF Annotations", 3, -8388608, 8388607)
"""BDF+: version byte 255 + "BIOSEMI", 24-bit samples, "BDF+C", "BDF Annotations"."""

TAL_DURATION = "\x15"
TAL_SEPARATOR = "\x14"
TAL_END = "\x00"
"""EDF+ §2.2.2: a TAL is +onset[\\x15duration]\\x14text\\x14...\\x00; unused bytes are \\x00."""

NUMBER_WIDTH = 8
"""EDF §header: physical and digital extrema, durations and counts are 8-character fields."""

RECORD_TARGET_S = 1.0
"""EDF+ recommends data records of about a second (and at most 61440 bytes): whole ticks."""

EQUIPMENT = "FES_Station"
MONTHS = ("JAN", "FEB", "MAR", "APR", "MAY", "JUN", "JUL", "AUG", "SEP", "OCT", "NOV", "DEC")
"""EDF+ §2.1.3: dates in the identification fields are dd-MMM-yyyy with English months."""

_UNIT_SUFFIX = re.compile(r"_(mA|us|nC)\d?$")  # units in names


def signal_unit(name: str) -> str:
    """The physical dimension of a tick field: from its unit suffix, rad for angles, else
    blank (λ̂, features and λ references are normalised)."""
    match = _UNIT_SUFFIX.search(name)
    if match is not None:
        return match.group(1)
    if name.startswith("theta_dot"):
        return "rad/s"
    return "rad" if name.startswith("theta") else ""


def write_edf(
    path: Path,
    metadata: SessionMetadata,
    columns: Columns,
    events: Sequence[ExportEvent],
    *,
    signals: Sequence[str] = DEFAULT_SIGNALS,
    bdf: bool = False,
    tick_period_s: float = SAMPLE_PERIOD_S,
) -> Path:
    """Write ``signals`` of the session as EDF+C (or BDF+C with ``bdf``) to ``path``."""
    variant = BDF_PLUS if bdf else EDF_PLUS
    ticks = check_columns(columns)
    missing = [name for name in signals if name not in columns]
    if missing:
        raise ValueError(f"signals {missing} are not in the recording")
    per_record = max(1, round(RECORD_TARGET_S / tick_period_s))
    duration_s = per_record * tick_period_s
    duration_field = _number(duration_s)
    if not math.isclose(float(duration_field), duration_s, rel_tol=0, abs_tol=1e-9):
        raise ValueError(f"a record of {per_record} ticks ({duration_s} s) has no exact EDF text")
    records = max(1, math.ceil(ticks / per_record))

    digital: list[np.ndarray] = []
    signal_headers: list[dict[str, str]] = []
    for name in signals:
        values = np.asarray(columns[name], dtype=np.float64)
        low, high = _physical_range(values, variant)
        digital.append(_to_digital(values, low, high, variant, records * per_record))
        signal_headers.append(
            _signal_header(name, signal_unit(name), low, high, variant, per_record)
        )

    annotations = _annotations(columns, events, ticks, tick_period_s)
    tals = _annotation_records(annotations, records, duration_s)
    annotation_samples = math.ceil(max(len(tal) for tal in tals) / variant.sample_bytes)
    signal_headers.append(
        _signal_header(variant.annotation_label, "", -1.0, 1.0, variant, annotation_samples)
    )

    header = _header(metadata, variant, signal_headers, records, duration_field)
    record_bytes = bytearray()
    for record in range(records):
        window = slice(record * per_record, (record + 1) * per_record)
        for samples in digital:
            record_bytes += _encode(samples[window], variant)
        record_bytes += tals[record].ljust(annotation_samples * variant.sample_bytes, b"\x00")
    path.write_bytes(header + bytes(record_bytes))
    return path


def _physical_range(values: np.ndarray, variant: Variant) -> tuple[float, float]:
    """The header's physical min/max: the data range, one step lower, rounded outwards to
    what 8 characters can hold."""
    finite = values[np.isfinite(values)]
    low, high = (float(finite.min()), float(finite.max())) if finite.size else (-1.0, 1.0)
    if high - low < 1e-6 * max(abs(low), abs(high), 1.0):  # constant: a range is still needed
        low, high = low - 1.0, high + 1.0
    steps = variant.digital_max - variant.digital_min
    low -= (high - low) / (steps - 1)
    return float(_number(low, direction=-1)), float(_number(high, direction=1))


def _to_digital(
    values: np.ndarray, low: float, high: float, variant: Variant, length: int
) -> np.ndarray:
    """EDF §header: physical = pmin + (digital - dmin) · (pmax - pmin) / (dmax - dmin)."""
    scale = (variant.digital_max - variant.digital_min) / (high - low)
    out = np.full(length, variant.digital_min, dtype=np.int64)  # padding: no data
    finite = np.isfinite(values)
    digital = np.rint((values[finite] - low) * scale + variant.digital_min)
    valid = np.flatnonzero(finite)
    out[valid] = np.clip(digital, variant.digital_min + 1, variant.digital_max)
    return out


def _encode(samples: np.ndarray, variant: Variant) -> bytes:
    """Little-endian two's complement, 2 (EDF) or 3 (BDF) bytes per sample."""
    as_bytes = samples.astype("<i4").view(np.uint8).reshape(-1, 4)
    return as_bytes[:, : variant.sample_bytes].tobytes()


def _annotations(
    columns: Columns,
    events: Sequence[ExportEvent],
    ticks: int,
    tick_period_s: float,
) -> list[tuple[float, str]]:
    """(onset from the first tick, text) of every event, phase change and the data end."""
    found: list[tuple[float, str]] = []
    # Events are at session time (server.session_clock); one without a tick of its own is
    # placed taking tick k at (k + 1) × Ta, as on the virtual clock (on the wall clock the
    # ticks start later by the devices' start-up): row 0's time, from its tick number.
    start_s = tick_period_s
    numbers = np.asarray(columns.get("tick", []), dtype=np.float64)
    if np.isfinite(numbers).any():
        first = int(np.flatnonzero(np.isfinite(numbers))[0])
        start_s = (float(numbers[first]) - first + 1) * tick_period_s
    if "phase" in columns:
        names = {code: phase.value for phase, code in PHASE_CODES.items()}
        phase = np.asarray(columns["phase"])
        changes = np.flatnonzero(np.r_[True, phase[1:] != phase[:-1]])
        for tick in changes:
            label = names.get(float(phase[tick]), "unknown") if np.isfinite(phase[tick]) else "?"
            found.append((tick * tick_period_s, f"phase {label}"))
    tick_numbers = np.asarray(columns["tick"]) if "tick" in columns else None
    for event in events:
        onset = event.t_s - start_s
        event_tick = (event.data or {}).get("tick")
        if tick_numbers is not None and isinstance(event_tick, int) and event_tick >= 0:
            # The event's own tick is its true place on the data's time axis.
            rows = np.flatnonzero(tick_numbers == event_tick)
            if rows.size:
                onset = float(rows[0]) * tick_period_s
        text = f"{event.kind}: {event.message}" if event.message else event.kind
        found.append((onset, text))
    found.append((ticks * tick_period_s, "end of recorded data"))
    return sorted(found, key=lambda item: item[0])


def _annotation_records(
    annotations: Sequence[tuple[float, str]], records: int, duration_s: float
) -> list[bytes]:
    """Each data record's TALs: its time-keeping TAL (EDF+ §2.2.4), then the annotations
    whose onset falls in it (the first and last record take those before and after)."""
    texts = [
        f"{_onset(record * duration_s)}{TAL_SEPARATOR}{TAL_SEPARATOR}{TAL_END}"
        for record in range(records)
    ]
    for onset, text in annotations:
        record = min(max(math.floor(onset / duration_s), 0), records - 1)
        clean = "".join(" " if ord(char) < 32 else char for char in text)  # no TAL delimiters
        texts[record] += f"{_onset(onset)}{TAL_SEPARATOR}{clean}{TAL_SEPARATOR}{TAL_END}"
    return [text.encode("utf-8") for text in texts]


def _onset(seconds: float) -> str:
    """EDF+ §2.2.2: onset with a mandatory sign, in seconds, no exponent."""
    text = f"{abs(seconds):.6f}".rstrip("0").rstrip(".")
    return f"{'-' if seconds < 0 else '+'}{text}"


def _number(value: float, direction: int = 0) -> str:
    """``value`` in at most 8 characters; ``direction`` -1/+1 rounds down/up, 0 to nearest."""
    for decimals in range(NUMBER_WIDTH - 1, -1, -1):
        scaled = value * 10**decimals
        whole = {-1: math.floor, 1: math.ceil}.get(direction, round)(scaled)
        text = f"{whole / 10**decimals:.{decimals}f}"
        if "." in text:
            text = text.rstrip("0").rstrip(".")
        if text == "-0":
            text = "0"
        if len(text) <= NUMBER_WIDTH:
            return text
    raise ValueError(f"{value} does not fit an {NUMBER_WIDTH}-character EDF number field")


def _signal_header(
    label: str, unit: str, low: float, high: float, variant: Variant, samples: int
) -> dict[str, str]:
    return {
        "label": label,
        "transducer": "" if label == variant.annotation_label else "FES Station tick signal",
        "dimension": unit,
        "physical_min": _number(low),
        "physical_max": _number(high),
        "digital_min": str(variant.digital_min),
        "digital_max": str(variant.digital_max),
        "prefiltering": "",
        "samples": str(samples),
        "reserved": "",
    }


def _header(
    metadata: SessionMetadata,
    variant: Variant,
    signals: Sequence[dict[str, str]],
    records: int,
    duration_field: str,
) -> bytes:
    start = metadata.start
    fixed = {
        # EDF+ §2.1.3: code, sex, birthdate, name; only the pseudonymous code is known.
        "patient": f"{metadata.subject_code} X X X",
        # EDF+ §2.1.3: "Startdate dd-MMM-yyyy", admin code, technician, equipment.
        "recording": f"Startdate {_edf_plus_date(start)} session-{metadata.session_id} X "
        f"{EQUIPMENT}",
        "startdate": start.strftime("%d.%m.%y"),
        "starttime": start.strftime("%H.%M.%S"),
        "header_bytes": str(HEADER_BYTES * (len(signals) + 1)),
        "reserved": variant.reserved,
        "records": str(records),
        "record_duration": duration_field,
        "signals": str(len(signals)),
    }
    header = bytearray(variant.version)
    for name, width in FIXED_FIELDS[1:]:
        header += _ascii(fixed[name], width, name)
    for name, width in SIGNAL_FIELDS:
        for signal in signals:
            header += _ascii(signal[name], width, f"{signal['label']} {name}")
    return bytes(header)


def _edf_plus_date(moment: datetime) -> str:
    return f"{moment.day:02d}-{MONTHS[moment.month - 1]}-{moment.year:04d}"


def _ascii(text: str, width: int, what: str) -> bytes:
    """EDF §header: printable US-ASCII (32..126), left-aligned, padded with spaces."""
    if len(text) > width or any(not 32 <= ord(char) <= 126 for char in text):
        raise ValueError(f"EDF header field {what}: {text!r} is not {width} printable ASCII")
    return text.ljust(width).encode("ascii")
