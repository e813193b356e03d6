"""Builds for the live view's process in tests/spa/test_live.py (picklable: the view's process imports them
from here)."""

from __future__ import annotations

import time


class Passthrough:
    """The raw batch is the batch (``topic -> Series``)."""

    def start(self) -> None:
        pass

    def __call__(self, raw):
        return raw


class Stalled(Passthrough):
    """A view that falls behind: each batch takes it ``delay_s``."""

    def __init__(self, delay_s: float):
        self.delay_s = delay_s

    def __call__(self, raw):
        time.sleep(self.delay_s)
        return raw

