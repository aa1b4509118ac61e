"""The run of a session: its runtime, recorders and monitor thread.

Events: arming builds the session's runtime on the :class:`~server.station_service.Station`
and a :class:`~server.recording.Recorder` on its ring (and an
:class:`~server.recording.EmgRecorder` on its raw eEMG ring). The session's own monitor thread
drains the supervisor's event log, hands every event to the recorder (the session's event
table) and writes the arming, limit, fault and stop events to the audit log (with the user the
event names, else the station); it ends the session on a fault or at the end of the protocol
whether or not the recorder works. The calibration and tuning results of the session are saved
as new calibration versions of the subject's muscles as each phase's result is applied (the
runtime's ``results_applied`` event, stored by the monitor thread, never the control thread),
and whatever is still unsaved when the session ends (however it ends), so that a crash loses no
finished calibration and the next session starts from them. A protocol's identification phase
is identified and stored (inactive) on a thread of its own once the end is stored
(:mod:`server.services.identification_phase`).

Recording faults: while armed, the runtime pauses and disarms once nothing was committed for
``recording_grace_s`` (:meth:`ControlRuntime.watch_recording`); the monitor then stores the
session as ``paused``. A state change the database refuses (the pause, the end) is kept by the
run and retried by its monitor, in order, until it lands; until then :meth:`SessionService.stop`
answers :class:`~server.services.errors.EndNotStored` (503) with the run's true end, and
:meth:`SessionService.recording_problem` (health, live feed) says what is not stored.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from sqlalchemy.orm import Session

from control_core.pipeline import PipelineConfig, PipelineResults
from server.db import repository
from server.db.models import (
    TERMINAL_SESSION_STATES,
    SessionState,
    StimulationSession,
    Subject,
    User,
)
from server.db.write_errors import describe_error, write_error_kind
from server.recording import (
    RUNTIME_CLOCK_FIELD,
    EmgRecorder,
    Recorder,
    RecorderConfig,
    SessionEvent,
    save_events,
)
from server.runtime.runtime import AppliedResults, ControlRuntime
from server.safety.events import EventKind, SafetyEvent
from server.safety.supervisor import FaultKind
from server.services.actor import Actor, user_row
from server.services.errors import StateConflictError
from server.services.identification_phase import store_phase_identification
from server.services.session_snapshot import MUSCLES, calibration_values
from server.session_clock import SessionClock

if TYPE_CHECKING:
    from server.services.sessions import SessionService

logger = logging.getLogger(__name__)

MONITOR_POLL_S = 0.05
STORE_RETRY_S = 0.5
"""How often the monitor retries a state change the database refused (a pause, the end)."""
END_TIMEOUT_S = 15.0
"""How long a stop waits for an end already under way (the recorder's flush is bounded by
``RecorderConfig.stop_timeout_s`` = 10 s)."""

IDENTIFICATION_TIMEOUT_S = 120.0
"""How long :meth:`SessionRun.join` waits for the identification phase's fit and store."""

ARMED_STATES = (SessionState.ARMED, SessionState.RUNNING)
"""States in which the session's stimulation was armed (a fault or a pause disarms)."""


def emergency_stop_reason(source: str) -> str:
    """The end reason of a session stopped by an emergency stop from ``source``."""
    return f"emergency stop by {source}"


class SessionRun:
    """The runtime, recorder and monitor thread of the session being run."""

    def __init__(
        self,
        service: SessionService,
        session_id: int,
        clinician: Actor,
        runtime: ControlRuntime,
        muscles: dict[int, str],
        calibrations: dict[int, dict[str, Any] | None],
        session_clock: SessionClock,
        *,
        identifies: bool = False,
    ) -> None:
        self.service = service
        self.identifies = identifies
        """The protocol has an identification phase: its result is stored after the end."""
        self.identifier: threading.Thread | None = None
        self.session_id = session_id
        self.clinician = clinician
        self.runtime = runtime
        self.session_clock = session_clock
        """Session time 0 (read once as the runtime began; the control thread never does)."""
        self.muscles = muscles
        self.calibrations = calibrations
        self._stored: dict[int, dict[str, Any]] = {}
        """Per muscle, the calibration values last stored by this run."""
        self._stored_final = False
        """The end stored the final results: a phase's event handled later is older."""
        self._results_lock = threading.Lock()  # one storing at a time: monitor and the end
        self.lock = threading.Lock()  # one transition at a time: requests and the monitor
        self.ended = threading.Event()
        self.state = SessionState.CREATED
        """The state the last transition of a request saved, or ``paused`` once the runtime
        paused for the recording (the heartbeat reads it, not the database); the end is
        ``ended``."""
        self.end_state: SessionState | None = None
        self.end_reason: str | None = None
        """How the run ended (set once, by the first :meth:`finish`)."""
        self._events: queue.SimpleQueue[SafetyEvent] = queue.SimpleQueue()
        self._pump_lock = threading.Lock()  # drained events reach the recorder in order
        self._store_lock = threading.Lock()
        self._unstored: list[Callable[[Session], None]] = []
        """State changes the database refused so far, oldest first (the monitor retries)."""
        self.store_error: str | None = None
        self._next_store_retry = 0.0
        self._audited = threading.Event()  # the monitor audited every event of the end
        self.recorder = Recorder(
            runtime.ring,
            session_id,
            service.session_factory,
            config=replace(
                service.recorder_config or RecorderConfig(), time_field=RUNTIME_CLOCK_FIELD
            ),
            now_s=lambda: runtime.clock.now_ns() / 1e9,
            session_clock=self.session_clock,
        )
        self.emg_recorder = EmgRecorder(
            runtime.emg_ring,
            session_id,
            service.session_factory,
            config=service.recorder_config,
            session_clock=self.session_clock,
        )
        runtime.watch_recording(self.recorder.unrecorded_since_s, service.recording_grace_s)
        self.monitor = threading.Thread(
            target=self._monitor, name=f"session-{session_id}-monitor", daemon=True
        )

    def start(self) -> None:
        self.recorder.start()
        self.emg_recorder.start()
        self.monitor.start()

    @property
    def stored(self) -> bool:
        """Whether the database holds every state change of the run (its end included).

        Lock-free (health asks it while a retry may wait on the database)."""
        return not self._unstored

    def _pump(self) -> None:
        """The supervisor's new events to the recorder (event table) and to the monitor."""
        with self._pump_lock:
            events = self.runtime.events.drain()
            self.recorder.add_events(events)
            for event in events:
                self._events.put(event)

    def _monitor(self) -> None:
        while True:
            self._pump()
            try:
                event = self._events.get(timeout=MONITOR_POLL_S)
            except queue.Empty:
                if self.ended.is_set():
                    self._audited.set()
                if self._retry_stores() and self.ended.is_set():
                    return
                continue
            self._handle(event)

    def _handle(self, event: SafetyEvent) -> None:
        """Audit ``event``, then act on it: a failing audit never keeps a fault from ending
        the session."""
        try:
            self.service._audit_event(self.session_id, event, self.session_clock)
        except Exception:  # the cause is in the log; the event is in the session's table
            logger.exception("session %d: %s not audited", self.session_id, event.kind)
        try:
            if event.kind is EventKind.RECORDING_STALLED:
                self._paused_by_runtime()
            if event.kind is EventKind.RESULTS_APPLIED:
                self.store_results(self.runtime.applied_results[event.data["index"]])
            end = _end_of(event)
            if end is not None:
                self.finish(*end, actor=None)
        except Exception:  # keep handling the rest; the cause is in the log
            logger.exception("session %d: monitor failed on %s", self.session_id, event.kind)

    def _paused_by_runtime(self) -> None:
        """The runtime paused and disarmed the session: store it as ``paused``."""
        with self.lock:
            if self.ended.is_set() or self.state not in ARMED_STATES:
                return
            self.state = SessionState.PAUSED
            self._store(self._write_pause)

    def _write_pause(self, db: Session) -> None:
        row = db.get_one(StimulationSession, self.session_id)
        if row.state in ARMED_STATES:  # a clinician's pause or stop may have come first
            repository.transition_session(db, row, SessionState.PAUSED, actor=None)

    def _store(self, write: Callable[[Session], None]) -> bool:
        """Apply ``write`` in a transaction after those still unstored; False if the
        database refused (the monitor retries every :data:`STORE_RETRY_S`)."""
        with self._store_lock:
            self._unstored.append(write)
        return self._retry_stores(now=True)

    def _retry_stores(self, *, now: bool = False) -> bool:
        """Apply the unstored state changes in order; True when none is left."""
        with self._store_lock:
            if self._unstored and not now and time.monotonic() < self._next_store_retry:
                return False
            while self._unstored:
                try:
                    with self.service.session_factory.begin() as db:
                        self._unstored[0](db)
                except Exception as error:
                    if write_error_kind(error) is None:  # a bug: retrying cannot cure it
                        logger.exception("session %d: state change dropped", self.session_id)
                        self._unstored.pop(0)
                        continue
                    message = describe_error(error)
                    if message != self.store_error:
                        logger.error("session %d: not stored yet: %s", self.session_id, message)
                    self.store_error = message
                    self._next_store_retry = time.monotonic() + STORE_RETRY_S
                    return False
                self._unstored.pop(0)
            self.store_error = None
            return True

    def finish(self, state: SessionState, reason: str, *, actor: Actor | None) -> bool:
        """End the session: stimulation off, recording flushed, results saved, state set.

        Returns False if it had ended already (another thread ended it first). The end is
        stored now or, if the database refuses it, by the monitor later (:attr:`stored`).
        """
        with self.lock:
            if self.ended.is_set():
                return False
            self.end_state, self.end_reason = state, reason
            try:
                self.service.station.end(reason)
                self._pump()  # the events of the end, saved with the recording's last chunk
                for recorder in (self.recorder, self.emg_recorder):
                    stats = recorder.stop()
                    if stats.fault is not None:
                        logger.error(
                            "session %d: recording incomplete: %s", self.session_id, stats.fault
                        )
                try:
                    self.store_results()
                except Exception:  # must not keep the session from ending; the log says why
                    logger.exception("session %d: storing its results failed", self.session_id)
                unsaved = [
                    event
                    for recorder in (self.recorder, self.emg_recorder)
                    for event in recorder.take_unsaved_events()
                ]
                ended = self._store(lambda db: self._write_end(db, state, reason, actor, unsaved))
                if ended and self.identifies:
                    self.identifier = threading.Thread(
                        target=store_phase_identification,
                        args=(self.service.session_factory, self.session_id, self.clinician.id),
                        name=f"session-{self.session_id}-identification",
                    )
                    self.identifier.start()
            finally:
                self.ended.set()
        return True

    def _write_end(
        self,
        db: Session,
        state: SessionState,
        reason: str,
        actor: Actor | None,
        unsaved: list[SessionEvent],
    ) -> None:
        """The events the recorder could not save and the end state (the results are stored
        before, on their own: see :meth:`store_results`)."""
        save_events(db, self.session_id, unsaved, self.session_clock)
        row = db.get_one(StimulationSession, self.session_id)
        if row.state not in TERMINAL_SESSION_STATES:
            repository.transition_session(
                db, row, state, actor=user_row(db, actor), end_reason=reason
            )

    def recording_problem(self) -> str | None:
        """What of this run is not being stored now (None: everything is)."""
        if not self.ended.is_set():
            for recorder in (self.recorder, self.emg_recorder):
                stats = recorder.stats()
                if stats.write_error is not None:
                    return (
                        f"the recording of session {self.session_id} cannot be written "
                        f"({stats.write_error_kind}): {stats.write_error}"
                    )
                if not stats.running:
                    return (
                        f"the recorder of session {self.session_id} stopped: "
                        f"{stats.fault or 'no reason given'}"
                    )
        if not self.stored:
            what = "end" if self.ended.is_set() else "state"
            return f"the {what} of session {self.session_id} is not stored yet: {self.store_error}"
        return None

    @contextmanager
    def acting(self) -> Iterator[None]:
        """Hold the transition lock of a session that has not ended (409 once it has)."""
        with self.lock:
            if self.ended.is_set():
                raise StateConflictError(
                    f"session {self.session_id} has just ended; reload it to see why"
                )
            yield

    def store_results(self, applied: AppliedResults | None = None) -> None:
        """Store the results of a phase (``applied``: the monitor on ``results_applied``) or
        the final ones (None: the end), each muscle's values only if new, in their own
        transaction, never on the control thread. Marked stored only once committed, so a
        failed write is retried at the next phase or the end."""
        with self._results_lock:
            if self._stored_final:
                return
            if applied is None:
                pipeline = self.runtime.tick.pipeline
                config, results = pipeline.config, pipeline.results
            else:
                config, results = applied.config, applied.results
            with self.service.session_factory.begin() as db:
                row = db.get_one(StimulationSession, self.session_id)
                stored = self._save_results(db, row, config, results)
            self._stored.update(stored)
            self._stored_final = applied is None

    def _save_results(
        self,
        db: Session,
        row: StimulationSession,
        config: PipelineConfig,
        results: PipelineResults,
    ) -> dict[int, dict[str, Any]]:
        """``results`` (applied to ``config``) not yet stored by this run, as new active
        calibration versions; returns the values added, per muscle."""
        subject = db.get_one(Subject, row.subject_id)
        clinician = db.get_one(User, self.clinician.id)
        added: dict[int, dict[str, Any]] = {}
        for muscle in MUSCLES:
            values = calibration_values(config, results, muscle, self.calibrations[muscle])
            if values is None or values == self._stored.get(muscle):
                continue
            found = results.muscle(muscle).lambda_range
            quality = None
            if found is not None and math.isfinite(found.fit_r_squared):
                quality = min(max(found.fit_r_squared, 0.0), 1.0)
            repository.create_calibration_version(
                db,
                subject=subject,
                muscle=self.muscles[muscle],
                values=values,
                quality=quality,
                raw_data={"source_session_id": row.id, "muscle_index": muscle},
                actor=clinician,
            )
            added[muscle] = values
        return added

    def join(self) -> None:
        """Wait until the monitor has audited the events of the end (and the identification
        phase's result is stored, if there is one)."""
        if threading.current_thread() is not self.monitor:
            self._audited.wait(END_TIMEOUT_S)
        if self.identifier is not None and threading.current_thread() is not self.identifier:
            self.identifier.join(IDENTIFICATION_TIMEOUT_S)


def _end_of(event: SafetyEvent) -> tuple[SessionState, str] | None:
    """How an event ends the session, if it does."""
    if event.kind is EventKind.PROTOCOL_ENDED:
        failure = event.data.get("failure")
        if failure is None:
            return SessionState.FINISHED, "the protocol completed"
        return SessionState.ABORTED, f"the protocol failed: {failure}"
    if event.kind is EventKind.FAULT and event.data.get("was_armed"):
        fault = event.data.get("fault")
        if fault == FaultKind.SHUTDOWN.value:
            return None  # a stop already under way
        if fault == FaultKind.EMERGENCY_STOP.value:
            return SessionState.ABORTED, emergency_stop_reason(str(event.data.get("source")))
        return SessionState.ABORTED, f"safety fault ({fault}): {event.message}"
    return None
