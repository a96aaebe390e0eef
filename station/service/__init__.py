"""The station service: the booth daemon, its REST API, the job queue and its workers.

One scan from the operator's click to a downloadable mesh, in the order of the modules:

- :mod:`station.service.settings` -- every knob, from ``LAYERSCAN_*`` environment variables, an
  optional TOML file (``LAYERSCAN_CONFIG``) or the command line; embedded defaults need nothing
  running (a SQLite file and a SQLite job queue under the data directory).
- :mod:`station.service.db`, :mod:`station.service.models`, ``migrations/`` -- the metadata:
  subject sessions, scans (one per capture of a layer, versioned), jobs, artifacts, API tokens, the
  audit log, axis calibrations, events, webhooks, workers.  SQLAlchemy 2 over SQLite or PostgreSQL
  (the URL decides), schema by Alembic.
- :mod:`station.service.storage` -- the artifact store: write-once, content-addressed folders
  under the data directory; every path that comes from a request is validated before it touches
  the disk.
- :mod:`station.service.booth` -- the devices (camera and turntable, from their specs), owned by
  the daemon: one capture at a time, each a scan whose Rotation becomes an artifact.
- :mod:`station.service.stages` -- the processing stages as a list (``fuse`` for every layer,
  ``fit`` for layer 0; ``extract`` for layers >= 1 joins as one function), and the planner that
  turns new artifacts into jobs.
- :mod:`station.service.jobs`, :mod:`station.service.queue`, :mod:`station.service.worker` -- the
  job lifecycle in the database (claim with a lease, heartbeat, retry with backoff, reclaim after a
  crash, idempotent results) and its delivery through Huey (SQLite storage or Redis).
- :mod:`station.service.api` -- the FastAPI application: tokens and roles, sessions, captures,
  uploads, scans, jobs, artifacts (range requests), devices, calibration, events (SSE), webhooks.
- :mod:`station.service.daemon` -- ``station serve``: the single process per booth that holds the
  devices, recovers what a crash interrupted, runs the API on uvicorn and supervises an embedded
  worker.

Around them: :mod:`~station.service.auth` (tokens and roles), :mod:`~station.service.events` (the
events table behind SSE and webhooks), :mod:`~station.service.webhooks`,
:mod:`~station.service.uploads` (unpacking uploaded archives safely),
:mod:`~station.service.processes` (a real station in child processes: ``station demo``, the tests
and benchmarks).  The commands are in :mod:`station.cli.service`, ``station bench api`` in
:mod:`station.bench.api`; images and compose files in ``docker/``.
"""
