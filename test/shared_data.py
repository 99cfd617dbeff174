"""Where the read-only shared material lives: `../shared` beside the checkout (as in CI)."""

from pathlib import Path

_BESIDE = Path(__file__).resolve().parents[2] / "shared"
SHARED = _BESIDE if _BESIDE.exists() else Path("/work/shared")
DLP_DIR = SHARED / "data" / "dlp"
DLP_PARKING_MAP = DLP_DIR / "parking_map.yml"
