"""BDF+ (24-bit) and EDF+ (16-bit) export of a session's raw eEMG frames.

Signals "eEMG muscle 1" and "eEMG muscle 2" at the amplifier's rate (4000 Hz), in µV: the
stimulus-locked frames of consecutive ticks laid end to end (frame k, 144 samples, starts at
the stimulus of tick k), so the file is continuous (BDF+C / EDF+C). Each data record holds
whole ticks (28 ticks = 1.008 s, as the per-tick export of :mod:`server.export.edf`), onsets
count from the first tick with raw eEMG. The annotation signal keeps each record's time
(EDF+ §2.2.4) and holds the phase changes and session events (placed as in
:mod:`server.export.edf`) and a "stimulus" annotation at every tick whose pulse reached a
muscle (stimulation current and pulse width > 0 on its channel).

Physical → digital as in :mod:`server.export.edf`: the physical range is the data's finite
range widened by one digital step, so the reserved digital minimum marks samples without data
(a missing frame, a lost tick, the last record's padding); the error is at most one step.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from control_core.signals import SAMPLE_PERIOD_S
from server.db.recording import EmgRecording
from server.export.data import Columns, ExportEvent, SessionMetadata
from server.export.edf import (
    BDF_PLUS,
    EDF_PLUS,
    RECORD_TARGET_S,
    _annotation_records,
    _annotations,
    _encode,
    _header,
    _number,
    _physical_range,
    _signal_header,
    _to_digital,
)

EMG_UNIT = "uV"
EMG_SCALE = 1e6
"""The frames are in volts (``control_core.signals.Measurement``); the file is in µV."""

EMG_TRANSDUCER = "eEMG electrodes, stimulus-locked frames"
STIMULUS = "stimulus"


def emg_signal_label(channel: int) -> str:
    """The label of muscle ``channel + 1``'s signal."""
    return f"eEMG muscle {channel + 1}"


def write_emg_edf(
    path: Path,
    metadata: SessionMetadata,
    emg: EmgRecording,
    events: Sequence[ExportEvent],
    columns: Columns | None = None,
    *,
    bdf: bool = True,
    tick_period_s: float = SAMPLE_PERIOD_S,
) -> Path:
    """Write the raw eEMG of the session as BDF+C (default) or EDF+C (``bdf=False``).

    ``columns`` are the per-tick signals (row i = tick ``metadata.first_tick + i``), used for
    the phase, stimulus and tick-placed event annotations.
    """
    variant = BDF_PLUS if bdf else EDF_PLUS
    ticks, channels, samples = emg.frames.shape
    if not math.isclose(samples / emg.sample_rate_hz, tick_period_s, rel_tol=1e-9):
        raise ValueError(
            f"frames of {samples} samples at {emg.sample_rate_hz} Hz do not fill a "
            f"{tick_period_s} s tick: they cannot be laid end to end"
        )
    per_record = max(1, round(RECORD_TARGET_S / tick_period_s))
    duration_s = per_record * tick_period_s
    duration_field = _number(duration_s)
    if not math.isclose(float(duration_field), duration_s, rel_tol=0, abs_tol=1e-9):
        raise ValueError(f"a record of {per_record} ticks ({duration_s} s) has no exact EDF text")
    records = max(1, math.ceil(ticks / per_record))
    record_samples = per_record * samples

    digital: list[np.ndarray] = []
    signal_headers: list[dict[str, str]] = []
    for channel in range(channels):
        values = emg.frames[:, channel, :].astype(np.float64).reshape(-1) * EMG_SCALE
        low, high = _physical_range(values, variant)
        digital.append(_to_digital(values, low, high, variant, records * record_samples))
        header = _signal_header(
            emg_signal_label(channel), EMG_UNIT, low, high, variant, record_samples
        )
        header["transducer"] = EMG_TRANSDUCER
        signal_headers.append(header)

    aligned = _aligned(columns or {}, metadata.first_tick, emg.first_tick, ticks)
    annotations = _annotations(aligned, events, ticks, tick_period_s)
    annotations += [(tick * tick_period_s, STIMULUS) for tick in _stimulus_ticks(aligned)]
    annotations.sort(key=lambda item: item[0])
    tals = _annotation_records(annotations, records, duration_s)
    annotation_samples = math.ceil(max(len(tal) for tal in tals) / variant.sample_bytes)
    signal_headers.append(
        _signal_header(variant.annotation_label, "", -1.0, 1.0, variant, annotation_samples)
    )

    header_bytes = _header(metadata, variant, signal_headers, records, duration_field)
    with path.open("wb") as handle:
        handle.write(header_bytes)
        for record in range(records):
            window = slice(record * record_samples, (record + 1) * record_samples)
            chunk = b"".join(_encode(signal[window], variant) for signal in digital)
            pad = annotation_samples * variant.sample_bytes
            handle.write(chunk + tals[record].ljust(pad, b"\x00"))
    return path


def _aligned(
    columns: Columns, columns_first: int, first_tick: int, ticks: int
) -> dict[str, np.ndarray]:
    """The per-tick ``columns`` on the eEMG's ticks (NaN where the recording has no row)."""
    out: dict[str, np.ndarray] = {}
    for name, column in columns.items():
        values = np.asarray(column, dtype=np.float64)
        row = np.full(ticks, np.nan)
        start = first_tick - columns_first  # row of the columns at eEMG tick 0
        lo, hi = max(start, 0), min(start + ticks, len(values))
        if hi > lo:
            row[lo - start : hi - start] = values[lo:hi]
        out[name] = row
    return out


def _stimulus_ticks(columns: Columns) -> np.ndarray:
    """The ticks whose pulse reached a muscle (current and pulse width > 0 on a channel)."""
    delivered: np.ndarray | None = None
    for muscle in (1, 2):
        current = columns.get(f"stim_current_mA{muscle}")
        width = columns.get(f"stim_pulse_width_us{muscle}")
        if current is None or width is None:
            continue
        with np.errstate(invalid="ignore"):
            sent = (np.asarray(current) > 0) & (np.asarray(width) > 0)
        delivered = sent if delivered is None else delivered | sent
    return np.empty(0, dtype=np.int64) if delivered is None else np.flatnonzero(delivered)
