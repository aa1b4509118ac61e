"""When decode errors on a serial link stop being line noise and become a fault.

The decoders resynchronise after every error record and never raise; the sessions decide when a
link is too bad to trust. A link faults when either holds:

- :data:`MAX_CONSECUTIVE_DECODE_ERRORS` error records in a row with no valid record between
  them (a wrong baud rate, another device, a stuck line: nothing decodes any more), or
- :data:`MAX_DECODE_ERRORS_IN_WINDOW` error records within :data:`DECODE_ERROR_WINDOW_S`, valid
  records or not (a link that corrupts a large share of its frames: what still decodes may be
  the rare corrupted frame that passed its checksum).

An error record stands for one run of skipped bytes (at most 4096 bytes,
:mod:`devices.stream_decoding`), so a flood of garbage is a few hundred records per megabyte and
faults within the first 40 kB. Pure bookkeeping: the caller passes the time of each record.
"""

from __future__ import annotations

from collections import deque

MAX_CONSECUTIVE_DECODE_ERRORS = 10
MAX_DECODE_ERRORS_IN_WINDOW = 25
DECODE_ERROR_WINDOW_S = 1.0


class DecodeErrorLimit:
    """Counts a link's decode errors; :meth:`error` says why the link faults, once it does."""

    def __init__(
        self,
        *,
        max_consecutive: int = MAX_CONSECUTIVE_DECODE_ERRORS,
        max_in_window: int = MAX_DECODE_ERRORS_IN_WINDOW,
        window_s: float = DECODE_ERROR_WINDOW_S,
    ) -> None:
        if max_consecutive < 1 or max_in_window < 1 or not window_s > 0:
            raise ValueError(
                "decode-error limits must be positive: "
                f"max_consecutive={max_consecutive!r}, max_in_window={max_in_window!r}, "
                f"window_s={window_s!r}"
            )
        self.max_consecutive = max_consecutive
        self.max_in_window = max_in_window
        self.window_s = window_s
        self._consecutive = 0
        self._times: deque[float] = deque(maxlen=max_in_window)

    def valid(self) -> None:
        """A valid record arrived: the run of consecutive errors ends."""
        self._consecutive = 0

    def error(self, t_s: float) -> str | None:
        """An error record arrived at ``t_s``; returns why the link faults now, or None."""
        self._consecutive += 1
        self._times.append(t_s)
        if self._consecutive >= self.max_consecutive:
            return (
                f"{self._consecutive} consecutive stretches of received bytes formed no valid frame"
            )
        if len(self._times) == self.max_in_window and t_s - self._times[0] < self.window_s:
            return (
                f"{self.max_in_window} decode errors within {t_s - self._times[0]:.2f} s "
                f"(at most {self.max_in_window - 1} per {self.window_s:g} s are tolerated)"
            )
        return None
