"""Fixtures shared by the HIL tests; pytest finds them here without an import."""
from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.hil.test_daemon_process import Rigged


@pytest.fixture
def rigged():
    r = Rigged()
    try:
        yield r
    finally:
        r.close()


@pytest.fixture
def short_dir() -> Iterator[Path]:
    """A fresh directory under /tmp: AF_UNIX socket paths are limited to 108 bytes."""
    d = Path(tempfile.mkdtemp(prefix="nrsock", dir="/tmp"))
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)
