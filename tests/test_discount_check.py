"""Training refuses a gamma other than the one the environment discounted options with."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rlselect.dataset import METADATA_NAME, DatasetError, DiscountMismatchError, check_discount


def _dataset(tmp_path: Path, gamma: float | None) -> Path:
    meta = {"mode": "options", "env": {} if gamma is None else {"gamma": gamma}}
    (tmp_path / METADATA_NAME).write_text(json.dumps(meta))
    return tmp_path


def test_matching_gamma_is_accepted(tmp_path: Path) -> None:
    check_discount(_dataset(tmp_path, 0.99), 0.99)


def test_mismatching_gamma_is_refused_naming_both(tmp_path: Path) -> None:
    with pytest.raises(DiscountMismatchError, match=r"gamma = 0\.99.*gamma = 0\.9") as err:
        check_discount(_dataset(tmp_path, 0.99), 0.9)
    assert isinstance(err.value, DatasetError)


def test_data_without_a_recorded_gamma_is_accepted(tmp_path: Path) -> None:
    check_discount(_dataset(tmp_path, None), 0.5)
