"""Paths for tests: the repository root and ../shared data (tests skip, with a reason, without it).

A plain module, not conftest.py: tests/service/ has its own conftest, and two modules named
``conftest`` cannot both be imported by name."""

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def shared_path(*parts: str) -> Path:
    """A path under ../shared, or skip the test with a reason when it is absent."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{p} is absent (the shared data folder is not beside the repository)")
    return p
