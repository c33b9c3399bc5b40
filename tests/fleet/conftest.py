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


REBOUND = "rebound.test"  # a name the browser resolves to 127.0.0.1, as DNS rebinding does


@pytest.fixture(scope="module")
def browser():
    """One headless Chromium per test module, driven by Playwright's sync API (which holds
    the test thread's event loop while it runs: asyncio code goes to another thread). It
    resolves REBOUND (a reserved .test name, nothing else) to 127.0.0.1."""
    from playwright.sync_api import sync_playwright

    args = ["--no-sandbox", f"--host-resolver-rules=MAP {REBOUND} 127.0.0.1"]
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium(), args=args)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def rebound_name() -> str:
    """The name ``browser`` resolves to 127.0.0.1: a DNS-rebound name, for the browser."""
    return REBOUND
