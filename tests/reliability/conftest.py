"""Helpers of the reliability suite live in ``faults.py`` (shared with ``scripts/soak.py``)."""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
for folder in (HERE, HERE.parent):  # faults.py here; zenoh_util.py & co. in tests/
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))
