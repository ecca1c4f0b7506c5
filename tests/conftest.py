"""Shared fixtures: one compiled scene per test module (compiling and building renderers takes ~1 s).

Under CI (CI=true) a test skipped for a missing prerequisite fails instead: a green run must have run it.
"""

from __future__ import annotations

import os

import pytest

from hgdagger.scene import FoldingScene, SceneConfig


@pytest.fixture(scope="module")
def scene():
    s = FoldingScene(SceneConfig())
    yield s
    s.close()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.skipped and os.environ.get("CI") == "true" and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        reason = reason.removeprefix("Skipped: ")
        report.outcome = "failed"
        report.longrepr = f"skipped under CI=true, where every prerequisite must be present: {reason}"
