"""Fixtures shared by the HIL tests; pytest finds them here without an import."""
from __future__ import annotations

import pytest

from tests.hil.test_daemon_process import Rigged


@pytest.fixture
def rigged():
    r = Rigged()
    try:
        yield r
    finally:
        r.close()
