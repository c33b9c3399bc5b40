"""Fixtures shared by the fleet tests: the headless Chromium the dashboard tests drive."""

from __future__ import annotations

import os
import shutil

import pytest


def chromium() -> str:
    """The Chromium to drive: $CELLFLEET_CHROMIUM, else Debian's ``chromium``."""
    path = os.environ.get("CELLFLEET_CHROMIUM") or shutil.which("chromium") or shutil.which(
        "chromium-browser")  # fmt: skip
    assert path, "the dashboard tests need Chromium: apt-get install chromium"
    return path


@pytest.fixture(scope="module")
def browser():
    """One headless Chromium per test module, driven by Playwright's sync API (which holds
    the test thread's event loop while it runs: asyncio code goes to another thread)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium(), args=["--no-sandbox"])
        try:
            yield b
        finally:
            b.close()
