"""The shared real recordings (../shared/data, ORIGINS.md there) for the tests that read them:
a test that needs one skips, saying which file and where they live, when it is absent."""

from __future__ import annotations

import os

import pytest

LOGS = "/work/shared/data/logs"


def real_log(name: str) -> str:
    """The path of the real autopilot log ``name`` in :data:`LOGS`, or a skip naming it."""
    p = os.path.join(LOGS, name)
    if not os.path.exists(p):
        pytest.skip(f"{p} absent (real logs live in {LOGS})")
    return p
