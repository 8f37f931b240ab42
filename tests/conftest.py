"""Shared fixtures: every test that runs malc writes its logs under a temporary folder."""

from __future__ import annotations

import pytest

from tests.helpers.malc import run_malc


@pytest.fixture
def malc():
    return run_malc
