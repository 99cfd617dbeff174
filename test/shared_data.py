"""Where the read-only shared material lives: ``../shared`` beside the checkout (as CI lays it),
or the folder named by ``PDPP_SHARED_DIR``. No other place is guessed.

Outside CI a missing folder lets the tests that need it skip (a developer's partial checkout);
under CI (``CI=true``) it is an error at import, with the reason, so the run fails instead of
looking green with those tests skipped.
"""

import os
from pathlib import Path

SHARED = Path(os.environ.get("PDPP_SHARED_DIR") or Path(__file__).resolve().parents[2] / "shared")
DLP_DIR = SHARED / "data" / "dlp"
DLP_PARKING_MAP = DLP_DIR / "parking_map.yml"


def under_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


if under_ci() and not DLP_PARKING_MAP.is_file():
    raise RuntimeError(
        f"CI=true but the shared material is missing: {DLP_PARKING_MAP} does not exist. CI lays a "
        f"copy of shared/ beside the checkout ({SHARED}); without it the DLP, replay and demo tests "
        "would skip and the run would look green. Lay ../shared (or set PDPP_SHARED_DIR)."
    )
