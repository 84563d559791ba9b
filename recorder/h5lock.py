"""The one lock every h5py call in sensorvault runs under."""

from __future__ import annotations

import threading

H5_LOCK = threading.RLock()
