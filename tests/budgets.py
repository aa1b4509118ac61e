"""The wall-clock budgets the ``timing`` tests hold the station to, each named once.

A budget is an upper bound on real time, so a loaded machine can break it without any bug: the
tests that assert one carry the ``timing`` marker and run on their own, one at a time, after
the rest of the suite (``make test``). Every other test waits on conditions with deadlines
(``tests/waiting.py``) and holds on any machine.
"""

from __future__ import annotations

EMERGENCY_STOP_REPLY_S = 0.1
"""An emergency stop's HTTP reply, whatever else fails (database, worker pool, recorder)."""

HELP_REPLY_S = 0.3
"""``fes-station ... --help``, from process start to exit (median of three)."""

SERVE_HEALTH_ANSWER_S = 2.0
"""``fes-station serve`` (simulated devices), from process start to ``/health`` answering (503
``starting`` while the API, the database and then the devices start, or 200): median of three.

The goal for a 2-core machine. serve listens before it imports the API and Alembic, migrates the
database or builds its devices (``fes_station/late_api.py``), so this is Python's start, the
command line, the settings (pydantic, SQLAlchemy's URL parsing) and uvicorn: about 1 s of CPU
time; ``bench/cli_startup.py`` prints the figure beside ``python -c pass``."""

TICK_COMMIT_S = 1.0
"""From a tick entering the ring to its being committed (visible to another connection): so a
killed station loses at most this much of its recording, plus the chunk being written."""

PTY_TWENTY_TICKS_S = 1.0
"""Twenty ticks of a 10 ms pty-emulator raster: 0.2 s of raster, five times over for scheduling."""

PTY_STOP_S = 0.1
"""A pty emulator's ``stop()`` with a 0.5 s tick pending: the stop must not wait out the tick."""

EMG_TRIGGER_SLACK_S = 0.02
"""A stimulus frame's arrival beyond the EMG emulator's output delay: one 2 ms EMG tick, one
2 ms frame of samples, and scheduling."""

IDLE_STEPS_SLACK_S = 0.1
"""28 idle subject steps (28 Ta = 1.008 s) against the wall clock, either way: about 3 Ta."""

EMG_STALL_REPORT_SLACK_S = 0.2
"""An EMG stall reported STALLED beyond the amplifier's stall timeout: its poll plus scheduling."""

EMG_READ_TIMEOUT_RETURN_S = 0.3
"""A stalled EMG ``read_frames(0.1)`` raising DeviceTimeout: the 0.1 s timeout plus 0.2 s slack."""

RAZOR_ABSENT_OVERSHOOT_S = 0.3
"""A silent Razor port declared absent beyond the start timeout: its reset and probe writes."""

CALL_TIMEOUT_OVERSHOOT_S = 0.2
"""A stimulator session's call returning beyond the caller's timeout (connect to a silent port,
an update under a frozen clock): its thread's poll interval plus scheduling."""

ACK_RESEND_SLACK_S = 0.1
"""A session acting on a missed ack beyond its ack deadline (resend, or a keep-alive's stall)."""

ACK_GIVE_UP_SLACK_S = 0.2
"""A session raising DeviceTimeout beyond its ack deadlines (every attempt's): the Stop it sends
on giving up, plus scheduling."""

LINK_LOSS_DETECT_S = 0.1
"""A pulled cable (pty hung up) seen as FAULTED: the session thread's next read."""

EMERGENCY_STOP_ON_WIRE_S = 0.05
"""An emergency stop's Stop on the wire with a backlog of queued updates: it jumps the queue, so
well under one 36 ms period plus scheduling."""

SM2_HANDSHAKE_S = 0.5
"""The RehaStim 2 handshake: the emulator's first Init goes out at its first tick."""

SM2_COMMAND_GAP_S = 0.6
"""The longest gap between the host's commands to a stimulating RehaStim 2: half its 1.2 s
watchdog, so a keep-alive is never one late write from the device stopping itself."""

EMULATED_STOP_S = 0.3
"""A confirmed Stop through the emulated station's drivers: RehaStim 2 ack deadline 100 ms,
two attempts, plus scheduling."""

EMULATED_MISSED_TICKS = 50
"""Ticks of the emulated station's 200 that may miss their frame or acknowledgement: its ticks
follow the frames, but a loaded host delivers some later than the tick clock's 10 ms margin or
an acknowledgement after the tick's budget (0 idle; 21-49 seen at load 10-15 on 2 CPUs)."""

UI_LIVE_PLOTS_REFRESH_P95_S = 0.01
"""One tab's live plots refreshed with a new tick (six charts of a 10 s window and their
numbers), p95: well inside the 27 ms between a poll of the UI publisher (9 ms after a tick's
deadline) and the next tick."""

EMULATED_STATION_SESSION_S = 240.0
"""A session of the end-to-end test of the emulated station (``devices emulate`` and ``serve``
as separate processes): its calibrations and tuning (about 20 s) and 30 s of angle control in
real time, with every angle-encoder and Razor frame reaching the station within its 60 ms
staleness limit, or the session aborts. On a host whose ordinary processes wait longer than
that for a CPU the frames wait too, whatever the station's threads' priorities: the kernel
hands a pty's bytes to its reader on a worker thread of the default policy
(``bench/pty_handover.py``)."""
