"""Fixtures shared by the test modules, and the suite's layers.

Each module belongs to one layer (marker), by what it needs to run:

- ``unit``: a function or a class on arrays and files, no process of its own;
- ``integration``: real devices' protocols and the pipeline's stages on the virtual booth (ptys,
  grbl-sim, the renderer, Warp), no service;
- ``e2e``: a real ``station serve``, a browser, a container.

``make test-fast`` runs the unit layer without the ``slow`` tests; ``make test`` runs everything.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from turntable_controllers import controller, grbl_build  # noqa: F401 (fixtures for the turntable modules)

UNIT = {
    "test_body_model",
    "test_cli_exit_codes",
    "test_cli_help",
    "test_gltf_export",
    "test_measure",
    "test_mocap",
    "test_mocap_mapping",
    "test_oakd",
    "test_packaging",
    "test_service_units",
    "test_synth",
    "test_turntable_protocol",
    "test_web_unit",
}
E2E_PREFIXES = ("test_service_", "test_web_", "test_container", "test_busy_host")


def layer_of(module: str) -> str:
    """The layer marker of a test module (its file name without ``.py``)."""
    if module in UNIT:
        return "unit"
    if module.startswith(E2E_PREFIXES):
        return "e2e"
    return "integration"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        item.add_marker(layer_of(Path(str(item.fspath)).stem))


@pytest.fixture(scope="module")
def api(station):
    """An HTTP client of the module's station, with its admin token."""
    st, token = station
    with st.client(token) as c:
        yield c
