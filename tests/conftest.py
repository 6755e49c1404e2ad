"""Suite-wide fixtures. Subpackages add their own conftest.py."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def fox_dir() -> Path:
    """The real photo set in ../shared/datasets/fox (50 images, reference poses)."""
    d = SHARED / "datasets" / "fox"
    if not (d / "transforms.json").exists():
        raise FileNotFoundError(f"{d} is missing: the suite needs ../shared beside the checkout")
    return d
