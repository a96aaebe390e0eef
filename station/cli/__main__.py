"""``python -m station.cli ...``: the ``station`` command."""

from station.cli.root import main

main()
