"""Where the shipped assets are (canonical object meshes, CoACD hulls, the default protocol and knowledge
base): the checkout's ``assets/`` for an editable install and the tests, else the copy a wheel installs
under ``<prefix>/share/geongrasp/assets``; ``GEONGRASP_ASSETS`` overrides both."""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["ASSETS", "asset_root"]

#: The subfolders a usable asset tree has.
_REQUIRED = ("objects", "hulls", "protocols", "kb")


def asset_root() -> Path:
    """The first asset tree that has every folder the package reads, in the order ``GEONGRASP_ASSETS``,
    the checkout, the installed copy; the checkout's path if none has (the reader that then opens a
    missing file says which)."""
    checkout = Path(__file__).resolve().parents[1] / "assets"
    env = os.environ.get("GEONGRASP_ASSETS")
    installed = Path(sys.prefix) / "share" / "geongrasp" / "assets"
    candidates = ([Path(env)] if env else []) + [checkout, installed]
    for root in candidates:
        if all((root / sub).is_dir() for sub in _REQUIRED):
            return root
    return checkout


#: The asset tree in use (see :func:`asset_root`).
ASSETS = asset_root()
