"""The login throttle on a stepped clock: the back-off sequence in seconds, per user and per
address independently, the last administrator's cap, and what a success clears."""

from __future__ import annotations

import pytest

from server.services.login_throttle import (
    MIN_FAILURE_MEMORY_S,
    LoginThrottle,
    LoginThrottledError,
    ThrottlePolicy,
    address_key,
    user_key,
)
from tests.server.stepped_clock import SteppedClock

POLICY = ThrottlePolicy(
    free_failures_per_user=3,
    free_failures_per_address=100,
    first_backoff_s=1.0,
    max_backoff_s=8.0,
    max_backoff_last_admin_s=2.0,
)


@pytest.fixture
def clock() -> SteppedClock:
    return SteppedClock()


def _throttle(clock: SteppedClock, policy: ThrottlePolicy = POLICY) -> LoginThrottle:
    return LoginThrottle(policy, clock)


def _refused_for(
    throttle: LoginThrottle, username: str, address: str, *, last_admin: bool = False
) -> int:
    with pytest.raises(LoginThrottledError) as refused:
        throttle.attempt(username, address, last_admin=last_admin)
    return refused.value.retry_after_s


def test_the_waits_double_after_the_free_failures_up_to_the_cap(clock: SteppedClock) -> None:
    throttle = _throttle(clock)
    for _ in range(3):  # free: no wait, nothing imposed
        assert throttle.attempt("alice", "10.0.0.1", last_admin=False).backoffs == ()
    waits = []
    for failure in range(4, 9):
        attempt = throttle.attempt("alice", "10.0.0.1", last_admin=False)
        [backoff] = attempt.backoffs
        assert (backoff.key, backoff.failures) == (user_key("alice"), failure)
        waits.append(backoff.wait_s)
        # Refused until the wait is over, with the seconds left rounded up.
        assert _refused_for(throttle, "alice", "10.0.0.1") == backoff.wait_s
        clock.advance(backoff.wait_s - 0.4)
        assert _refused_for(throttle, "alice", "10.0.0.1") == 1
        clock.advance(0.4)
    assert waits == [1.0, 2.0, 4.0, 8.0, 8.0]
    # A refused attempt does not count: the count is that of the attempts let through.
    assert throttle.failures(user_key("alice")) == 8


def test_the_last_admin_waits_at_most_their_cap_on_either_key(clock: SteppedClock) -> None:
    policy = ThrottlePolicy(
        free_failures_per_user=2,
        free_failures_per_address=2,
        first_backoff_s=1.0,
        max_backoff_s=8.0,
        max_backoff_last_admin_s=2.0,
    )
    throttle = _throttle(clock, policy)
    for _ in range(9):
        attempt = throttle.attempt("root", "10.0.0.9", last_admin=True)
        assert all(backoff.wait_s <= 2.0 for backoff in attempt.backoffs)
        clock.advance(2.0)
    last = throttle.attempt("root", "10.0.0.9", last_admin=True)
    assert [(b.key, b.failures, b.wait_s) for b in last.backoffs] == [
        (user_key("root"), 10, 2.0),
        (address_key("10.0.0.9"), 10, 2.0),
    ]
    clock.advance(0.5)
    assert _refused_for(throttle, "root", "10.0.0.9", last_admin=True) == 2
    # The same counts for anyone but the last administrator: the full cap (8 s, 7.5 s left).
    assert _refused_for(throttle, "root", "10.0.0.9", last_admin=False) == 8


def test_users_and_addresses_are_throttled_independently(clock: SteppedClock) -> None:
    policy = ThrottlePolicy(
        free_failures_per_user=3,
        free_failures_per_address=4,
        first_backoff_s=5.0,
        max_backoff_s=60.0,
        max_backoff_last_admin_s=10.0,
    )
    throttle = _throttle(clock, policy)
    for _ in range(4):
        throttle.attempt("alice", "10.0.0.1", last_admin=False)
    # alice waits from any address; another user from that address does not (yet).
    assert _refused_for(throttle, "alice", "10.0.0.2") == 5
    assert throttle.attempt("bob", "10.0.0.1", last_admin=False).backoffs[0].key == address_key(
        "10.0.0.1"
    )
    # Now 10.0.0.1 has failed 5 times (free: 4): everyone from it waits, bob elsewhere not.
    assert _refused_for(throttle, "carol", "10.0.0.1") == 5
    assert throttle.attempt("bob", "10.0.0.3", last_admin=False).backoffs == ()
    assert throttle.failures(user_key("bob")) == 2
    assert throttle.failures(address_key("10.0.0.3")) == 1


def test_a_success_clears_the_user_and_gives_the_address_only_its_attempt_back(
    clock: SteppedClock,
) -> None:
    throttle = _throttle(clock)
    for _ in range(3):
        throttle.attempt("alice", "10.0.0.1", last_admin=False)
    throttle.attempt("mallory", "10.0.0.1", last_admin=False)
    good = throttle.attempt("alice", "10.0.0.1", last_admin=False)
    assert throttle.failures(address_key("10.0.0.1")) == 5
    throttle.succeeded(good)
    assert throttle.failures(user_key("alice")) == 0
    assert throttle.failures(address_key("10.0.0.1")) == 4
    # alice's three free failures are hers again.
    for _ in range(3):
        assert throttle.attempt("alice", "10.0.0.1", last_admin=False).backoffs == ()


def test_failures_are_forgotten_after_the_memory_and_beyond_the_key_limit(
    clock: SteppedClock,
) -> None:
    throttle = _throttle(clock)
    assert POLICY.failure_memory_s == MIN_FAILURE_MEMORY_S  # 4 × 8 s is less than an hour
    for _ in range(4):
        throttle.attempt("alice", "10.0.0.1", last_admin=False)
    assert throttle.failures(user_key("alice")) == 4
    clock.advance(MIN_FAILURE_MEMORY_S + 1.0)
    assert throttle.attempt("alice", "10.0.0.1", last_admin=False).backoffs == ()
    assert throttle.failures(user_key("alice")) == 1

    small = _throttle(clock, ThrottlePolicy(max_tracked_keys=4))
    for name in ("u1", "u2", "u3"):
        small.attempt(name, "10.0.0.7", last_admin=False)
    # 3 users + 1 address = 4 keys; one more user pushes out the oldest (u1).
    small.attempt("u4", "10.0.0.7", last_admin=False)
    assert [small.failures(user_key(name)) for name in ("u1", "u2", "u3", "u4")] == [0, 1, 1, 1]
    assert small.failures(address_key("10.0.0.7")) == 4


def test_an_absurdly_long_username_is_one_key() -> None:
    assert user_key("x" * 10_000) == user_key("x" * 65 + "y")


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ({"free_failures_per_user": 0}, "free of back-off"),
        ({"first_backoff_s": 0.0}, "first back-off"),
        ({"first_backoff_s": 10.0, "max_backoff_s": 5.0}, "first back-off"),
        ({"max_backoff_last_admin_s": 1000.0}, "last administrator"),
        ({"max_tracked_keys": 0}, "one key"),
    ],
)
def test_an_inconsistent_policy_is_refused(bad: dict[str, float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ThrottlePolicy(**bad)  # type: ignore[arg-type]


def test_a_withdrawn_attempt_counts_for_neither_key(clock: SteppedClock) -> None:
    throttle = _throttle(clock)
    throttle.attempt("alice", "10.0.0.1", last_admin=False)
    unchecked = throttle.attempt("alice", "10.0.0.1", last_admin=False)
    throttle.withdrawn(unchecked)
    assert throttle.failures(user_key("alice")) == 1
    assert throttle.failures(address_key("10.0.0.1")) == 1
