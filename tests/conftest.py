"""Suite-wide settings.

With ``FES_REQUIRE_OPTIONAL=1`` (set by ``.ci/run``) a skipped test is a failure: in CI every
PostgreSQL and browser test must really run.
"""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "fes",
    deadline=None,
    derandomize=True,
    database=None,  # every run, here and in CI, tests the same examples
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("fes")

REQUIRE_OPTIONAL = os.environ.get("FES_REQUIRE_OPTIONAL") == "1"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]):
    outcome = yield
    report = outcome.get_result()
    if REQUIRE_OPTIONAL and report.skipped:
        report.outcome = "failed"
        report.longrepr = (
            f"skipped, but FES_REQUIRE_OPTIONAL=1 requires it to run: {report.longrepr}"
        )
