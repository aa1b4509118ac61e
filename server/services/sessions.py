"""Sessions and protocols: what a session runs, its life cycle, and how it is recorded.

A session belongs to a subject, a clinician and a station. It is created with a protocol
(``control_core.protocol``, checked against the subject's model before anything runs) and a
full parameter snapshot — the identification, the calibrations, the set-up's channel limits,
the safe angle range and the pipeline configuration — from which its runtime is later built,
so what ran is exactly what was saved. States (``repository.SESSION_TRANSITIONS``)::

    created --arm--> armed --start--> running --pause--> paused --resume--> armed -> running
       |               |                 |                  |
       +---------------+--------stop / emergency stop / fault / protocol end---> finished |
                                                                                 aborted

``finished`` is a normal end (a stop, or the protocol completed); ``aborted`` an abnormal one
(emergency stop, a safety fault while armed, a failed protocol, the station shut down); each
end has a reason. Pausing disarms (a pause is a latched stop), so resuming re-arms and is a
clinician's action like arming. One session at a time per station.

Heartbeat: a session created with ``heartbeat_timeout_s`` (0.2 .. 60 s, saved in its snapshot)
runs under a supervisor that latches stimulation off (fault ``heartbeat_lost``, which ends the
session) unless :meth:`SessionService.heartbeat` is called at least that often while it is
armed: a dead-man's switch for remote scripts (docs/safety.md). The heartbeat only reads
memory (the run's state and its runtime), never the database, unless it is refused.

The snapshot is built by :mod:`server.services.session_snapshot`, the run (its runtime,
recorders and monitor thread) is :mod:`server.services.session_run`, the reads are
:mod:`server.services.session_queries`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from concurrent.futures import Future
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from control_core.errors import ParameterError
from server.db import repository
from server.db.models import (
    TERMINAL_SESSION_STATES,
    Event,
    SessionState,
    StimulationSession,
    Subject,
    User,
)
from server.json_values import json_ready
from server.recording import RecorderConfig
from server.runtime.runtime import CommandRefused
from server.runtime.sensor_recovery import SensorNotRecovered
from server.safety.events import EventKind, SafetyEvent
from server.safety.supervisor import ArmRefused, LimitsRefused, SupervisorState
from server.services.actor import Actor, user_row
from server.services.audit_outbox import AuditOutbox, AuditRecord
from server.services.errors import EndNotStored, StateConflictError
from server.services.identification_phase import identification_phases
from server.services.session_queries import SessionView, get_session, session_view
from server.services.session_run import ARMED_STATES, SessionRun, emergency_stop_reason
from server.services.session_snapshot import (
    MUSCLES,
    checked_model,
    parameter_snapshot,
    session_plan,
)
from server.session_clock import SessionClock
from server.settings import DEFAULT_RECORDING_GRACE_S
from server.station_service import Station, StationBusy

logger = logging.getLogger(__name__)

ANNOTATION = "annotation"
"""The event kind of a note a user adds to a session."""

AUDITED_EVENTS = frozenset(
    {
        EventKind.ARMED,
        EventKind.ARM_REFUSED,
        EventKind.DISARMED,
        EventKind.FAULT,
        EventKind.STIMULATOR_STOPPED,
        EventKind.STOP_UNCONFIRMED,
        EventKind.LIMITS_CHANGED,
        EventKind.LIMITS_REFUSED,
        EventKind.RECORDING_STALLED,
    }
)
"""Supervisor events that also go to the audit log (docs/safety.md)."""

ACTOR_KEYS = ("clinician", "by", "source")
"""Where a supervisor event names the user who caused it (the session layer passes usernames)."""

OPEN_STATES = (SessionState.ARMED, SessionState.RUNNING, SessionState.PAUSED)
"""States in which the session's runtime exists and may stimulate."""

HEARTBEAT_STATES = ARMED_STATES
"""States in which a session accepts a heartbeat (a paused session is disarmed)."""

MIN_HEARTBEAT_TIMEOUT_S = 0.2
"""Shortest heartbeat timeout: 5.6 periods of 36 ms, so one late tick or a GC pause of the
script's host does not stop a session."""

MAX_HEARTBEAT_TIMEOUT_S = 60.0
"""Longest heartbeat timeout: beyond a minute the switch would no longer stop a runaway
stimulation in useful time."""


@dataclass(frozen=True, slots=True)
class HeartbeatView:
    """The answer to a heartbeat: the session is still armed or running."""

    session_id: int
    state: SessionState
    heartbeat_timeout_s: float | None


@dataclass(frozen=True, slots=True)
class EmergencyStopView:
    """The answer to an emergency stop (always given: the stop is never refused).

    ``session_id`` is the session that was running on the station and now ends ``aborted``
    (None: none was running); ``state`` is the station's stimulation state after the stop
    (the supervisor's: ``faulted`` once a session's runtime latched it).
    """

    stopped: bool
    station_id: str
    session_id: int | None
    state: str
    detail: str


def checked_heartbeat_timeout(value: object) -> float | None:
    """``heartbeat_timeout_s`` of a new session: None (off) or a number of seconds in
    :data:`MIN_HEARTBEAT_TIMEOUT_S` .. :data:`MAX_HEARTBEAT_TIMEOUT_S` (ParameterError)."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ParameterError(
            "heartbeat_timeout_s", f"must be a number of seconds or null: {value!r}"
        )
    timeout = float(value)
    if not (
        math.isfinite(timeout) and MIN_HEARTBEAT_TIMEOUT_S <= timeout <= MAX_HEARTBEAT_TIMEOUT_S
    ):
        raise ParameterError(
            "heartbeat_timeout_s",
            f"must be {MIN_HEARTBEAT_TIMEOUT_S:g} .. {MAX_HEARTBEAT_TIMEOUT_S:g} s or null "
            f"(no heartbeat), got {value!r}",
        )
    return timeout


def _emergency_stop_detail(has_station: bool, requested: int | None, ended: int | None) -> str:
    """What an emergency stop did, in words (the reply's ``detail``)."""
    if not has_station:
        return "this server has no station devices: nothing stimulates here"
    parts = ["stimulation latched off"]
    if requested is not None and requested != ended:
        parts.insert(0, f"no running session had id {requested}")
    parts.append("no session was running" if ended is None else f"session {ended} ends aborted")
    return "; ".join(parts)


class SessionService:
    """Creates sessions and runs them on this server's station (module docstring)."""

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        station_id: str,
        station: Station | None,
        *,
        station_starting: bool = False,
        recorder_config: RecorderConfig | None = None,
        recording_grace_s: float = DEFAULT_RECORDING_GRACE_S,
    ) -> None:
        self.session_factory = session_factory
        self.station_id = station_id
        self._station = station
        self._station_starting = station_starting  # its devices are being built (serve)
        self.recorder_config = recorder_config
        self.recording_grace_s = recording_grace_s
        self._lock = threading.Lock()  # creating sessions and runs
        self._run: SessionRun | None = None
        self.audit = AuditOutbox(session_factory).start()
        """Audit entries of the safety paths, written when the database accepts them."""

    @property
    def station(self) -> Station:
        """The station's devices and runtime; 409 on a server without devices, or whose devices
        are still starting."""
        if self._station is None and self._station_starting:
            raise StateConflictError(
                f"station {self.station_id} is starting: its devices are not ready yet; retry "
                "once GET /health reports ok"
            )
        if self._station is None:
            raise StateConflictError(
                f"station {self.station_id} has no devices attached to this server: sessions "
                "run on a server started with `fes-station serve`"
            )
        return self._station

    def attach_station(self, station: Station) -> None:
        """Run sessions on ``station`` from now on: the devices built after the API started
        listening (:mod:`server.station_startup`)."""
        self._station = station
        self._station_starting = False

    # -- create ----------------------------------------------------------------------------

    def create(
        self,
        *,
        subject_code: str,
        protocol: dict[str, Any],
        user: Actor,
        heartbeat_timeout_s: float | None = None,
    ) -> SessionView:
        """A new session in state ``created`` with its protocol and parameter snapshot.

        With ``heartbeat_timeout_s`` (seconds, see :func:`checked_heartbeat_timeout`) a lost
        heartbeat latches stimulation off (module docstring); None: no heartbeat needed.
        """
        timeout = checked_heartbeat_timeout(heartbeat_timeout_s)
        with self._lock, self.session_factory.begin() as db:
            subject = repository.get_subject(db, subject_code)
            identification, supervisor = checked_model(db, subject, protocol)
            snapshot = parameter_snapshot(
                db, subject, self.station, identification, supervisor, protocol, timeout
            )
            open_row = db.scalar(
                select(StimulationSession)
                .where(
                    StimulationSession.station_id == self.station_id,
                    StimulationSession.state.not_in(TERMINAL_SESSION_STATES),
                )
                .limit(1)
            )
            if open_row is not None:
                raise StateConflictError(
                    f"session {open_row.id} is still {open_row.state.value} on station "
                    f"{self.station_id}: stop it first (one session at a time per station)"
                )
            row = repository.create_session(
                db,
                subject=subject,
                clinician=db.get_one(User, user.id),
                station_id=self.station_id,
                protocol=protocol,
                parameter_snapshot=snapshot,
            )
            return session_view(db, row)

    # -- arm, start, pause, resume ---------------------------------------------------------

    def arm(self, session_id: int, user: Actor) -> SessionView:
        """Arm stimulation (clinician): builds the session's runtime and recorder on the first
        arming; stimulation starts from zero under the snapshot's channel limits."""
        with self._lock:
            row = self._open_row(session_id, SessionState.CREATED)
            with self.session_factory() as db:
                subject = db.get_one(Subject, row.subject_id)
                setup = repository.get_active_setup(db, subject)
            expected = row.parameter_snapshot["setup_version"]
            if setup is None or setup.version != expected:
                now = "none" if setup is None else f"v{setup.version}"
                raise StateConflictError(
                    f"the active set-up of {subject.code!r} changed since session {session_id} "
                    f"was created (v{expected} -> {now}): create a new session with these limits"
                )
            run = self._run
            if run is None or run.session_id != session_id:
                run = self._begin(row)
        with run.acting():
            self.command(run.runtime.arm(user.username), refused="arming refused")
            return self._transition(session_id, SessionState.ARMED, user)

    def start(self, session_id: int, user: Actor) -> SessionView:
        """Start the protocol of an armed session."""
        run = self.run_of(session_id, SessionState.ARMED)
        _, protocol = session_plan(self._row(session_id).parameter_snapshot)
        with run.acting():
            self.command(run.runtime.load_protocol(protocol), refused="start refused")
            return self._transition(session_id, SessionState.RUNNING, user)

    def pause(self, session_id: int, user: Actor) -> SessionView:
        """Hold the protocol and disarm: stimulation stops until a clinician resumes."""
        run = self.run_of(session_id, SessionState.RUNNING)
        with run.acting():
            self.command(run.runtime.pause(), refused="pause refused")
            self.command(
                run.runtime.disarm("session paused", by=user.username), refused="pause refused"
            )
            return self._transition(session_id, SessionState.PAUSED, user)

    def resume(self, session_id: int, user: Actor) -> SessionView:
        """Re-arm (clinician) and continue the protocol where it was paused (``armed`` if it
        had not started: the runtime paused it for the recording; start it next)."""
        run = self.run_of(session_id, SessionState.PAUSED)
        with run.acting():
            self.command(run.runtime.arm(user.username), refused="re-arming refused")
            armed = self._transition(session_id, SessionState.ARMED, user)
            self.command(run.runtime.resume(), refused="resume refused")
            if not run.runtime.protocol_active:
                return armed
            return self._transition(session_id, SessionState.RUNNING, user)

    # -- heartbeat -------------------------------------------------------------------------

    def heartbeat(self, session_id: int) -> HeartbeatView:
        """A remote script is alive: restart the session's heartbeat timeout.

        The accepted path reads memory only (no database, no lock a tick or a transition
        holds): the session must be this station's current run, armed or running, with
        stimulation armed. Otherwise 404 (unknown) or 409 naming the state.
        """
        accepted = self.accept_heartbeat(session_id)
        if accepted is not None:
            return accepted
        # Refused: the database says why (404 unknown, 409 naming its state or station).
        row = self._open_row(session_id, *HEARTBEAT_STATES)
        raise StateConflictError(
            f"session {session_id} is {row.state.value} but has no runtime on station "
            f"{self.station_id} (the server restarted, or the state is changing): retry or stop it"
        )

    def accept_heartbeat(self, session_id: int) -> HeartbeatView | None:
        """The memory half of :meth:`heartbeat` (the event loop may call it): the accepted
        heartbeat, a 409 if its run is not armed, or None if this is not the current run."""
        run = self._run
        if run is not None and run.session_id == session_id and not run.ended.is_set():
            state = run.state
            if state in HEARTBEAT_STATES:
                runtime = run.runtime
                supervisor = runtime.supervisor
                if supervisor.armed:
                    runtime.heartbeat()
                    return HeartbeatView(session_id, state, supervisor.config.heartbeat_timeout_s)
                faults = ", ".join(fault.kind.value for fault in supervisor.faults)
                latched = f" ({faults})" if faults else ""
                raise StateConflictError(
                    f"session {session_id} is {state.value} but stimulation is "
                    f"{supervisor.state.value}{latched}: a heartbeat needs it armed, and "
                    "re-arming is a clinician's action"
                )
        return None

    # -- stops -----------------------------------------------------------------------------

    def stop(self, session_id: int, user: Actor) -> SessionView:
        """End the session normally (``finished``; ``aborted`` if it was never armed).

        The run of this station's session ends without reading the database first; if its
        end cannot be stored (yet), :class:`EndNotStored` says how it ended.
        """
        run = self._run
        if (
            run is not None
            and run.session_id == session_id
            and not (run.ended.is_set() and run.stored)
        ):
            current = run.state
        else:
            current = self._open_row(session_id, SessionState.CREATED, *OPEN_STATES).state
        state = SessionState.FINISHED
        reason = f"stopped by {user.username}"
        if current is SessionState.CREATED:
            state, reason = SessionState.ABORTED, f"{reason} before it was armed"
        self._end(session_id, state, reason, user)
        return self.view(session_id)

    def emergency_stop(
        self, user: Actor, *, source: str, session_id: int | None = None
    ) -> EmergencyStopView:
        """Stimulation off at once (any user), ahead of every queue and lock, from memory only:
        no database, no lock a request or a tick holds, so the event loop may call it.

        Never refused: it always stops the station. The session running on it (whatever
        ``session_id`` asked for) then ends ``aborted`` on a thread of its own, and the stop is
        audited through the outbox (written when the database accepts it). ``source`` says
        where the stop came from (the route), ``session_id`` which session the caller meant.
        """
        if self._station is not None:
            self._station.emergency_stop(user.username)
        run = self._run
        running = run if run is not None and not run.ended.is_set() else None
        ended = None if running is None else running.session_id
        view = None if self._station is None else self._station.view
        state = SupervisorState.DISARMED if view is None else view.runtime.supervisor.state
        detail = _emergency_stop_detail(self._station is not None, session_id, ended)
        self.audit.submit(
            AuditRecord(
                action="emergency_stop",
                target=f"station:{self.station_id}" if ended is None else f"session:{ended}",
                after={
                    "source": source,
                    "requested_session_id": session_id,
                    "session_id": ended,
                    "state": state.value,
                    "detail": detail,
                },
                actor=user.username,
                station_id=self.station_id,
            )
        )
        threading.Thread(
            target=self._end_after_emergency_stop,
            args=(running, session_id, emergency_stop_reason(user.username), user),
            name="emergency-stop-end",
            daemon=True,
        ).start()
        return EmergencyStopView(
            stopped=self._station is not None,
            station_id=self.station_id,
            session_id=ended,
            state=state.value,
            detail=detail,
        )

    def _end_after_emergency_stop(
        self, running: SessionRun | None, session_id: int | None, reason: str, user: Actor
    ) -> None:
        """The database half of an emergency stop: the running session ends ``aborted``; a
        session asked for that is open here without a runtime (never armed, or the server
        restarted) is aborted too."""
        try:
            if running is not None:
                running.finish(SessionState.ABORTED, reason, actor=user)
                running.join()
            elif session_id is not None:
                with self.session_factory.begin() as db:
                    row = db.get(StimulationSession, session_id)
                    if (
                        row is not None
                        and row.station_id == self.station_id
                        and row.state not in TERMINAL_SESSION_STATES
                    ):
                        repository.transition_session(
                            db,
                            row,
                            SessionState.ABORTED,
                            actor=user_row(db, user),
                            end_reason=reason,
                        )
        except Exception:  # stimulation is off already; the cause is in the log
            logger.exception("emergency stop: ending session %s failed", session_id)

    def close(self, reason: str) -> None:
        """Server shutdown: the running session ends ``aborted`` with its recording flushed."""
        run = self._run
        if run is not None and not run.ended.is_set():
            run.finish(SessionState.ABORTED, reason, actor=None)
            run.join()
        self.audit.close()

    # -- annotations and live statistics ---------------------------------------------------

    def annotate(
        self, db: Session, session_id: int, note: str, data: dict[str, Any] | None, user: Actor
    ) -> Event:
        """Add a user's note to the session's event log, now: at the session time and UTC of
        its run's clock, or (a session that never ran here) at session time 0 and now (audited:
        ``session.annotate``)."""
        get_session(db, session_id)
        t_s, occurred_at = 0.0, datetime.now(UTC)
        run = self._run
        if run is not None and run.session_id == session_id:
            clock = run.session_clock
            t_s = clock.session_time_s(run.runtime.clock.now_ns() / 1e9)
            occurred_at = clock.utc(t_s)
        event = repository.add_event(
            db,
            session_id=session_id,
            t_s=t_s,
            kind=ANNOTATION,
            message=note,
            data={"by": user.username, **(data or {})},
            occurred_at=occurred_at,
        )
        # The event log holds the note and its data; the audit log who wrote it and where.
        repository.append_audit(
            db,
            actor=user_row(db, user),
            action="session.annotate",
            target=f"session:{session_id}",
            after={"event_id": event.id, "t_s": t_s, "note": note},
            station_id=self.station_id,
        )
        return event

    def recording_problem(self) -> str | None:
        """What of the current run is not being stored now (health, live feed); None: all."""
        run = self._run
        return None if run is None else run.recording_problem()

    def live_statistics(self, session_id: int) -> dict[str, Any]:
        """Ticks, loop timing, recorder and supervisor state of the session's runtime (the
        run's own state: no database read, so it answers while the database fails)."""
        run = self._run
        if run is None or run.session_id != session_id:
            row = self._row(session_id)
            raise StateConflictError(
                f"session {session_id} is {row.state.value} and has no runtime on station "
                f"{self.station_id} (it was never armed here, or the server restarted)"
            )
        status = self.station.status()
        return {
            "session_id": session_id,
            "state": (run.end_state or run.state).value,
            "ticks": run.runtime.ticks,
            "timing": run.runtime.timing_statistics(),
            "recorder": asdict(run.recorder.stats()),
            "recording_problem": run.recording_problem(),
            "supervisor": status.supervisor,
            "faults": status.faults,
            "phase": status.phase,
            "latest": json_ready(status.latest),
        }

    # -- helpers ---------------------------------------------------------------------------

    def view(self, session_id: int) -> SessionView:
        """A fresh read of the session (its own transaction: the monitor may have changed it)."""
        with self.session_factory() as db:
            return session_view(db, get_session(db, session_id))

    def _row(self, session_id: int) -> StimulationSession:
        with self.session_factory() as db:
            return get_session(db, session_id)

    def _open_row(self, session_id: int, *states: SessionState) -> StimulationSession:
        """The session, if it is on this station and in one of ``states`` (409 naming its
        state otherwise)."""
        row = self._row(session_id)
        if row.station_id != self.station_id:
            raise StateConflictError(
                f"session {session_id} belongs to station {row.station_id}, not {self.station_id}"
            )
        if row.state not in states:
            allowed = " or ".join(state.value for state in states)
            raise StateConflictError(
                f"session {session_id} is {row.state.value}; this needs it {allowed}"
            )
        return row

    def run_of(self, session_id: int, *states: SessionState) -> SessionRun:
        """The run of ``session_id`` if it is in one of ``states`` (409 naming its state, or
        that it has no runtime here)."""
        self._open_row(session_id, *states)
        run = self._run
        if run is None or run.session_id != session_id or run.ended.is_set():
            raise StateConflictError(
                f"session {session_id} has no runtime on this server (it restarted): stop it"
            )
        return run

    def _begin(self, row: StimulationSession) -> SessionRun:
        """The session's runtime, recorder and monitor (called with ``_lock`` held)."""
        plan, _ = session_plan(row.parameter_snapshot)
        try:
            runtime = self.station.begin(row.id, plan)
        except (StationBusy, SensorNotRecovered) as error:
            raise StateConflictError(str(error)) from None
        view = self.station.view  # the runtime just begun: runs begin under the service's lock
        assert view is not None
        assert view.runtime is runtime
        calibrations = row.parameter_snapshot["calibrations"]
        with self.session_factory() as db:
            clinician = Actor.of(db.get_one(User, row.clinician_id))
        run = SessionRun(
            self,
            row.id,
            clinician,
            runtime,
            muscles={m: calibrations[str(m)]["muscle"] for m in MUSCLES},
            calibrations={m: calibrations[str(m)]["values"] for m in MUSCLES},
            session_clock=view.session_clock,
            identifies=bool(identification_phases(row.parameter_snapshot)),
        )
        run.start()
        self._run = run
        return run

    def command(self, future: Future[None], *, refused: str) -> None:
        """Wait until ``future``'s command applied; a refusal is a 409 starting ``refused``."""
        try:
            self.station.apply(future)
        except (ArmRefused, LimitsRefused, CommandRefused) as error:
            raise StateConflictError(f"{refused}: {error}") from None
        except (TimeoutError, RuntimeError) as error:
            # The control thread stopped or hangs: the session cannot go on (a fault ends it).
            raise StateConflictError(
                f"{refused}: the control runtime did not apply it ({error})"
            ) from None

    def _transition(self, session_id: int, state: SessionState, user: Actor) -> SessionView:
        with self.session_factory.begin() as db:
            row = get_session(db, session_id)
            repository.transition_session(db, row, state, actor=user_row(db, user))
            view = session_view(db, row)
        run = self._run
        if run is not None and run.session_id == session_id:
            run.state = state  # saved: the heartbeat may now rely on it
        return view

    def _end(self, session_id: int, state: SessionState, reason: str, user: Actor) -> None:
        run = self._run
        if run is not None and run.session_id == session_id:
            run.finish(state, reason, actor=user)
            run.join()
            if not run.stored:
                raise EndNotStored(
                    session_id,
                    run.end_state or state,
                    run.end_reason or reason,
                    run.store_error or "not tried yet",
                )
            return
        # Never armed on this server (or it restarted): nothing runs, only the state changes.
        with self.session_factory.begin() as db:
            row = get_session(db, session_id)
            if row.state not in TERMINAL_SESSION_STATES:
                repository.transition_session(
                    db, row, state, actor=user_row(db, user), end_reason=reason
                )

    def _audit_event(self, session_id: int, event: SafetyEvent, clock: SessionClock) -> None:
        """An arming, limit, fault or stop event in the audit log (monitor thread), through the
        outbox: queued at once, written when the database accepts it; at session time, as in
        the session's event log."""
        if event.kind not in AUDITED_EVENTS:
            return
        names = (event.data.get(key) for key in ACTOR_KEYS)
        self.audit.submit(
            AuditRecord(
                action=f"safety.{event.kind.value}",
                target=f"session:{session_id}",
                after={
                    "message": event.message,
                    "tick": event.tick,
                    "t_s": clock.session_time_s(event.t_s),
                    **event.data,
                },
                actor=next((name for name in names if isinstance(name, str)), None),
                station_id=self.station_id,
                # When it happened (an event made outside an EventLog has no wall time: now).
                at=datetime.fromtimestamp(event.wall_time_s or time.time(), UTC),
            )
        )
