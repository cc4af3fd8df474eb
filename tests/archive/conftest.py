"""Fixtures of the archive tests."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture
def archive(tmp_path: Path) -> Path:
    """An archive directory that does not exist yet (the writer makes it)."""
    return tmp_path / "runs"
