"""A dataset's ``metadata.json``: the config, seeds and package versions that produced the data."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rlselect.atomic_files import atomic_write_json
from rlselect.dataset_errors import DiscountMismatchError, MetadataError
from rlselect.dataset_format import METADATA_NAME


def write_metadata(root: Path, metadata: Mapping[str, Any]) -> None:
    """Write ``metadata.json`` atomically (config, seeds, versions)."""
    atomic_write_json(Path(root) / METADATA_NAME, dict(metadata))


def read_metadata(root: Path) -> dict[str, Any]:
    """Read ``metadata.json`` (empty dict if absent); :class:`MetadataError` if unreadable."""
    path = Path(root) / METADATA_NAME
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MetadataError(f"unreadable {path}: {exc}") from exc
    if not isinstance(data, dict):
        raise MetadataError(f"unreadable {path}: a JSON {type(data).__name__}, not an object")
    return data


def recorded_env(metadata: Mapping[str, Any]) -> dict[str, Any]:
    """The environment description of a dataset's metadata (``env``; empty when the data has
    none yet, e.g. a collection that committed no episode, or when it is not an object)."""
    env = metadata.get("env")
    return dict(env) if isinstance(env, Mapping) else {}


def package_versions() -> dict[str, str]:
    """Versions of the packages that shape the data (absent ones as ``"not installed"``)."""
    import platform
    from importlib import metadata as importlib_metadata

    versions = {"python": platform.python_version()}
    for name in ("aql-map", "numpy", "torch", "gymnasium", "eclipse-sumo", "libsumo", "osqp"):
        try:
            versions[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def check_discount(root: Path, gamma: float) -> None:
    """Refuse to train with ``gamma`` on data whose option rewards used another discount.

    The environment discounts the reward *inside* an option with its own gamma
    (``metadata.json``: ``env.gamma``); the trainer discounts the next state with gamma^k.
    Both must be the same number, or the targets mix two discount factors.
    """
    env_gamma = recorded_env(read_metadata(Path(root))).get("gamma")
    if env_gamma is not None and not math.isclose(float(env_gamma), gamma, rel_tol=0.0, abs_tol=1e-12):
        raise DiscountMismatchError(
            f"{root}: the data was collected with gamma = {env_gamma} (env.gamma in {METADATA_NAME}), "
            f"training asks for gamma = {gamma}"
        )
