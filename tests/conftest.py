"""Shared pytest fixtures."""

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The project's shared folder (format pages, external data): the repo's sibling ``../shared``."""
    return Path(__file__).resolve().parents[1].parent / "shared"
