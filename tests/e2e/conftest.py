"""Shared browser fixture for the e2e tests: Debian's chromium driven by Playwright."""

import os

import pytest

CHROMIUM = "/usr/bin/chromium"
# Headless software rendering (SwiftShader gives WebGL without a GPU); no network side traffic.
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
    "--enable-unsafe-swiftshader",
]


@pytest.fixture(scope="session")
def browser():
    """A Playwright chromium Browser (never `playwright install`: the system chromium is used)."""
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is missing (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield browser
        browser.close()
