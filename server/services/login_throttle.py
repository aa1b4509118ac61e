"""Login throttling: exponential back-off per username and per client address, pure logic.

Every password check costs an Argon2 hash (64 MiB, a quarter of a second), so the throttle is
asked *before* the hash: :meth:`LoginThrottle.attempt` either refuses at once
(:class:`LoginThrottledError`, the seconds to wait) or counts the attempt as a failure of its
username and of its address; a login that then succeeds calls :meth:`LoginThrottle.succeeded`,
which clears the username's failures and takes the attempt back from the address (one whose
password could not be checked at all, :meth:`LoginThrottle.withdrawn`, from both). Counting
before the hash means that attempts made in parallel are throttled like attempts made one
after another.

A key (a username or an address) may fail :attr:`ThrottlePolicy.free_failures_per_user` (or
``…_per_address``) times in a row without waiting; after each further failure it must wait
``first_backoff_s · 2^k`` (k = 0, 1, 2 … for the 1st, 2nd, 3rd failure beyond the free ones), at
most ``max_backoff_s``. An attempt on the station's last active administrator waits at most
``max_backoff_last_admin_s`` on either key, so that an attacker guessing that account's
password cannot keep the one person who can manage accounts out for long (their guesses are
still slowed to one per that many seconds). A key's failures are forgotten once it has not
failed for :attr:`ThrottlePolicy.failure_memory_s`; at most ``max_tracked_keys`` keys are
remembered (the oldest are forgotten first), so a flood of made-up usernames cannot grow
memory without bound.

The clock is injected (monotonic seconds), so tests step it instead of sleeping. Thread-safe:
one lock around a few dictionary operations, never held during I/O or hashing.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from server.db.models import USERNAME_LENGTH

MIN_FAILURE_MEMORY_S = 3600.0
"""Failures are remembered for at least an hour after the last one."""


class LoginThrottledError(Exception):
    """Too many failed logins: the caller must wait :attr:`retry_after_s` seconds."""

    def __init__(self, retry_after_s: int, reason: str) -> None:
        super().__init__(f"too many failed logins {reason}; try again in {retry_after_s} s")
        self.retry_after_s = retry_after_s


@dataclass(frozen=True, slots=True)
class ThrottlePolicy:
    """The thresholds of :class:`LoginThrottle` (module docstring; ``server.settings``)."""

    free_failures_per_user: int = 5
    free_failures_per_address: int = 20
    first_backoff_s: float = 1.0
    max_backoff_s: float = 900.0
    max_backoff_last_admin_s: float = 60.0
    max_tracked_keys: int = 10_000

    def __post_init__(self) -> None:
        if min(self.free_failures_per_user, self.free_failures_per_address) < 1:
            raise ValueError("at least one failure must be free of back-off")
        if not 0.0 < self.first_backoff_s <= self.max_backoff_s:
            raise ValueError("the first back-off must be positive and at most the longest")
        if not 0.0 < self.max_backoff_last_admin_s <= self.max_backoff_s:
            raise ValueError("the last administrator's back-off must be within the longest")
        if self.max_tracked_keys < 1:
            raise ValueError("at least one key must be tracked")

    @property
    def failure_memory_s(self) -> float:
        """How long a key's failures are remembered after its last one: several of the longest
        waits, so that a key guessing at the longest wait's pace keeps waiting that long."""
        return max(MIN_FAILURE_MEMORY_S, 4.0 * self.max_backoff_s)

    def backoff_s(self, failures: int, free_failures: int, *, last_admin: bool) -> float:
        """How long a key must wait after its ``failures``-th failure in a row."""
        beyond = failures - free_failures
        if beyond <= 0:
            return 0.0
        cap = self.max_backoff_last_admin_s if last_admin else self.max_backoff_s
        # min() before the power would overflow: 2^k only matters while below the cap.
        return min(self.first_backoff_s * 2.0 ** min(beyond - 1, 64), cap)


@dataclass(slots=True)
class _Failures:
    count: int
    last_s: float  # clock time of the last failure


@dataclass(frozen=True, slots=True)
class Backoff:
    """A back-off a failed attempt imposed on one key (for the audit log)."""

    key: str
    failures: int
    wait_s: float


@dataclass(frozen=True, slots=True)
class Attempt:
    """A login attempt the throttle let through (already counted as a failure)."""

    username: str
    address: str
    backoffs: tuple[Backoff, ...]
    """What this attempt imposes if it fails: the keys it put into back-off."""


def user_key(username: str) -> str:
    # Longer names cannot exist; they share one key rather than each taking memory.
    return f"user:{username[: USERNAME_LENGTH + 1]}"


def address_key(address: str) -> str:
    return f"address:{address}"


class LoginThrottle:
    """Failed logins per username and per address, and the back-off they impose."""

    def __init__(self, policy: ThrottlePolicy, clock: Callable[[], float] = time.monotonic) -> None:
        self.policy = policy
        self._clock = clock
        self._failures: OrderedDict[str, _Failures] = OrderedDict()  # oldest failure first
        self._lock = threading.Lock()

    def attempt(self, username: str, address: str, *, last_admin: bool) -> Attempt:
        """Let an attempt through, counted as a failure, or raise :class:`LoginThrottledError`.

        ``last_admin``: ``username`` is the station's last active administrator (shorter cap).
        """
        keys = (
            (user_key(username), self.policy.free_failures_per_user, "for this user"),
            (address_key(address), self.policy.free_failures_per_address, "from this address"),
        )
        with self._lock:
            now = self._clock()
            self._forget_older_than(now - self.policy.failure_memory_s)
            for key, free, reason in keys:
                wait_s = self._remaining_s(key, free, now, last_admin=last_admin)
                if wait_s > 0.0:
                    raise LoginThrottledError(max(1, math.ceil(wait_s)), reason)
            backoffs = []
            for key, free, _reason in keys:
                failures = self._count(key, now)
                wait_s = self.policy.backoff_s(failures, free, last_admin=last_admin)
                if wait_s > 0.0:
                    backoffs.append(Backoff(key, failures, wait_s))
        return Attempt(username, address, tuple(backoffs))

    def succeeded(self, attempt: Attempt) -> None:
        """The attempt's password was right: its user starts afresh, its address gets the
        attempt back (but not its earlier failures: one's own account does not make guesses
        at others' free)."""
        with self._lock:
            self._failures.pop(user_key(attempt.username), None)
            self._take_back(address_key(attempt.address))

    def withdrawn(self, attempt: Attempt) -> None:
        """The password could not be checked (the database failed): the attempt counts for
        neither key, so that an outage does not keep anyone out afterwards."""
        with self._lock:
            self._take_back(user_key(attempt.username))
            self._take_back(address_key(attempt.address))

    def failures(self, key: str) -> int:
        """Failures in a row remembered for ``key`` (:func:`user_key`, :func:`address_key`)."""
        with self._lock:
            failures = self._failures.get(key)
            return 0 if failures is None else failures.count

    def _remaining_s(self, key: str, free: int, now: float, *, last_admin: bool) -> float:
        failures = self._failures.get(key)
        if failures is None:
            return 0.0
        wait_s = self.policy.backoff_s(failures.count, free, last_admin=last_admin)
        return failures.last_s + wait_s - now

    def _count(self, key: str, now: float) -> int:
        failures = self._failures.pop(key, None) or _Failures(0, now)
        failures.count += 1
        failures.last_s = now
        self._failures[key] = failures  # to the end: the most recent failure
        while len(self._failures) > self.policy.max_tracked_keys:
            self._failures.popitem(last=False)
        return failures.count

    def _take_back(self, key: str) -> None:
        failures = self._failures.get(key)
        if failures is not None:
            failures.count -= 1
            if failures.count <= 0:
                del self._failures[key]

    def _forget_older_than(self, cutoff_s: float) -> None:
        while self._failures:
            key, oldest = next(iter(self._failures.items()))
            if oldest.last_s >= cutoff_s:
                return
            del self._failures[key]
