"""Where the shipped files live, in a source checkout, a pip install or a colcon install."""

from __future__ import annotations

import os
from pathlib import Path

PACKAGE_ROOT = Path(__file__).resolve().parent
DEFAULT_MODEL_NAME = "pdpp_sim.pt"


def _share_dir() -> Path | None:
    try:
        from ament_index_python.packages import get_package_share_directory  # ROS installs only
    except ImportError:
        return None
    try:
        return Path(get_package_share_directory("pdpp_ros"))
    except Exception:  # PackageNotFoundError: not installed through colcon
        return None


def shipped_file(kind: str, name: str) -> Path:
    """``models/…`` or ``bags/…`` from the source tree, else from ``share/pdpp_ros``."""
    candidate = PACKAGE_ROOT.parent / kind / name
    if candidate.exists():
        return candidate
    share = _share_dir()
    if share is not None and (share / kind / name).exists():
        return share / kind / name
    return candidate  # the caller reports it as missing, with this path


def default_model_path() -> Path:
    """The shipped model; ``PDPP_MODEL`` overrides it."""
    env = os.environ.get("PDPP_MODEL")
    return Path(env) if env else shipped_file("models", DEFAULT_MODEL_NAME)
