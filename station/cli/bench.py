"""``station bench NAME``: run one of the benchmarks (:mod:`station.bench`)."""

from __future__ import annotations

from enum import Enum
from typing import Annotated

import typer


class Benchmark(str, Enum):
    """The benchmarks of :mod:`station.bench` (``BENCHMARKS``)."""

    body_model = "body-model"
    fusion = "fusion"
    fit = "fit"
    garments = "garments"
    api = "api"
    animate = "animate"


def bench(
    name: Annotated[Benchmark, typer.Argument(help="Benchmark to run.", case_sensitive=False)],
) -> None:
    """Run a benchmark; its last output line is one JSON object of figures."""
    from station import bench as benchmarks

    benchmarks.run(name.value)
