"""Where the shared real recordings live: ``../shared/testdata`` beside the checkout.

``SENSORVAULT_TESTDATA`` overrides it; ``/work/shared/testdata`` is the fallback for a
checkout that is not laid out beside ``shared/``.
"""

from __future__ import annotations

import os
from pathlib import Path


def testdata_dir() -> Path:
    env = os.environ.get("SENSORVAULT_TESTDATA")
    if env:
        return Path(env)
    beside = Path(__file__).resolve().parents[2] / "shared" / "testdata"
    return beside if beside.is_dir() else Path("/work/shared/testdata")


TESTDATA = testdata_dir()
LUMINAR = TESTDATA / "embag_luminar_pointcloud.bag"
TILT = TESTDATA / "plotjuggler_tilt_laser.bag"
