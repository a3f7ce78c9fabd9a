"""Skips for a missing test dependency fail the suite when ``FNAV_STRICT_SKIPS=1``
(``scripts/test.sh`` sets it): a test that skips because a package is absent would otherwise
pass in CI with nothing run. Missing-dependency skips are ``pytest.importorskip``'s ("could not
import ...") and those whose reason starts with :data:`MISSING_DEPENDENCY`; other skips (no real
VLN-CE files in a fresh clone, no ``strace``) stay skips.

conftest.py imports the two hooks below, which is how pytest finds them.
"""

from __future__ import annotations

import os

import pytest

#: The start of the reason of every skip for a missing test dependency (besides importorskip's).
MISSING_DEPENDENCY = "missing test dependency:"
_IMPORTORSKIP = "could not import"


def strict() -> bool:
    return os.environ.get("FNAV_STRICT_SKIPS") == "1"


def _reason(report) -> str:
    longrepr = report.longrepr
    reason = longrepr[2] if isinstance(longrepr, tuple) and len(longrepr) == 3 else str(longrepr)
    return reason.removeprefix("Skipped: ")


def _fail_if_missing_dependency(report, where: str) -> None:
    if not (strict() and report.skipped):
        return
    reason = _reason(report)
    if reason.startswith((_IMPORTORSKIP, MISSING_DEPENDENCY)):
        report.outcome = "failed"
        report.longrepr = (f"{where}: skipped for a missing test dependency ({reason}); the suite needs every one "
                           f"(scripts/setup.sh installs them; FNAV_STRICT_SKIPS=1 makes this a failure)")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _fail_if_missing_dependency(outcome.get_result(), item.nodeid)


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _fail_if_missing_dependency(outcome.get_result(), collector.nodeid)
