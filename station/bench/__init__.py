"""Benchmarks (``station bench NAME``): each prints progress lines and, as its last line, one JSON
object of figures; none fails on a missed target (the JSON says).  One module per benchmark, and
``harness.py``, the real station in child processes that the API benchmark and the tests start.

This package is kept apart from the station's runtime: nothing outside it imports it except the
``station bench`` command (``station/cli/bench.py``) and the tests.
"""

from __future__ import annotations

import importlib
import json

#: name -> (module in this package, function returning the figures)
BENCHMARKS = {
    "body-model": ("body", "body_model"),
    "fusion": ("fusion", "fusion"),
    "fit": ("body", "fit"),
    "garments": ("garments", "garments"),
    "api": ("api", "api"),
    "animate": ("animate", "animate"),
}


def run(name: str) -> dict:
    """Run benchmark ``name``, print its figures as the last line of JSON, and return them."""
    if name not in BENCHMARKS:
        raise KeyError(f"unknown benchmark {name!r}; available: {', '.join(BENCHMARKS)}")
    module, function = BENCHMARKS[name]
    result = getattr(importlib.import_module(f"station.bench.{module}"), function)()
    print(json.dumps(result))
    return result
