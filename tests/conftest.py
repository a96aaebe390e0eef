"""Fixtures shared by the test modules that run a station (each defines its own ``station``)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def api(station):
    """An HTTP client of the module's station, with its admin token."""
    st, token = station
    with st.client(token) as c:
        yield c
