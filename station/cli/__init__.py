"""The ``station`` command line, one module per command group, each failing and warning through
``errors.py``; ``root.py`` is the ``station`` app that registers them all.

``app`` and ``main`` (the entry point, ``station = "station.cli:app"``) load ``root.py`` on first
use: running one group's module alone (``python -m station.cli.service serve``, what the test
harness starts) then loads only that group.
"""


def __getattr__(name: str):
    if name in ("app", "main"):
        from station.cli import root

        globals().update(app=root.app, main=root.main)
        return globals()[name]
    raise AttributeError(f"module 'station.cli' has no attribute {name!r}")
