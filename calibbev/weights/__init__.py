"""The default checkpoint shipped with the package (``lite``, trained on the simulator; docs/MODEL_CARD.md)."""

from __future__ import annotations

from pathlib import Path

from calibbev.errors import NotFoundError

WEIGHTS_DIR = Path(__file__).resolve().parent
DEFAULT_CHECKPOINT = WEIGHTS_DIR / "calibbev-lite.pt"


def default_checkpoint() -> Path:
    if not DEFAULT_CHECKPOINT.is_file():
        raise NotFoundError(f"the default checkpoint {DEFAULT_CHECKPOINT} is missing; reinstall calibbev or pass "
                            "--checkpoint")
    return DEFAULT_CHECKPOINT
