"""Shared fixtures: the real LM-O sample and small synthetic datasets."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
LMO_SAMPLE = REPO.parent / "shared" / "data" / "lmo-sample"
BOP_REFERENCE = REPO.parent / "shared" / "data" / "bop_reference_errors.npz"


@pytest.fixture(scope="session")
def lmo_root() -> Path:
    """Root of the real LM-O sample (../shared/data/lmo-sample); skipped where it is absent."""
    if not (LMO_SAMPLE / "models" / "models_info.json").is_file():
        pytest.skip(f"real LM-O sample not found at {LMO_SAMPLE}")
    return LMO_SAMPLE


@pytest.fixture(scope="session")
def bop_reference_path() -> Path:
    """The BOP-toolkit reference errors (../shared/data/bop_reference_errors.npz); skipped where absent."""
    if not BOP_REFERENCE.is_file():
        pytest.skip(f"BOP reference errors not found at {BOP_REFERENCE}")
    return BOP_REFERENCE
