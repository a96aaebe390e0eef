"""The processing stages that follow a capture, as a list; the planner turns them into jobs.

A stage is a function from input artifacts to one output artifact (a folder of files), with:

- ``name``: the job kind (``fuse``);
- ``produces``: the artifact kind it writes (``scan``);
- ``applies(layer)``: the layers it runs on (``fit`` will be ``layer == 0``, ``extract`` ``layer >= 1``);
- ``inputs(ctx)``: the artifacts it needs, looked up through :class:`PlanContext` (this scan's
  ``rotation``; later the body ``fit`` made from layer 0, the garments of the layers below), or
  ``None`` while one of them does not exist yet -- the stage waits, and is planned again whenever
  an artifact of the session is made;
- ``params(settings)``: the settings that change its result (voxel size, ...);
- ``run(run)``: does the work in ``run.out`` (a staging folder) and returns a small summary dict
  stored with the artifact.  Raise :class:`StageInputError` for inputs that can never work (no
  retry); anything else is retried up to ``job_max_attempts``.

Idempotency: a job's ``inputs_key`` is the SHA-256 of (stage name, stage version, each input's
content hash, params).  An artifact records the key it was made from, unique per (session, layer,
kind, key): the same inputs give the same artifact version, never a duplicate, however often the
job runs, is retried or is re-run.

Adding the next stages is one function and one entry each, e.g.::

    def _run_fit(run: StageRun) -> dict:
        scan = trimesh.load(run.inputs["scan"] / "scan.ply")
        body = fit_body(scan.vertices, ...)              # pipeline.body.fit
        write_rigged_body(body, run.out / "body.npz")
        return {"residual_mm": ...}

    Stage("fit", produces="body", applies=lambda layer: layer == 0,
          inputs=lambda ctx: ctx.need(scan=ctx.artifact("scan")),
          params=lambda s: {}, run=_run_fit)

    Stage("extract", produces="garment", applies=lambda layer: layer >= 1,
          inputs=lambda ctx: ctx.need(scan=ctx.artifact("scan"), body=ctx.artifact("body", layer=0),
                                      **{f"garment_{k}": ctx.artifact("garment", layer=k) for k in range(1, ctx.layer)}),
          params=lambda s: {}, run=_run_extract)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from station.service.models import Artifact, Scan
from station.service.settings import ServiceSettings


class StageInputError(ValueError):
    """The inputs cannot give a result (a malformed rotation, ...): the job fails without retries."""


class StageAborted(RuntimeError):
    """The job was cancelled or its lease was taken over while it ran."""


@dataclasses.dataclass
class StageRun:
    """What a stage's ``run`` gets.

    Attributes:
        inputs: name -> the input artifact's folder (read only).
        artifacts: name -> a dict describing the input artifact (id, kind, version, content_hash).
        params: the stage's parameters, as planned.
        out: an empty folder to write the output artifact's files into.
        session_id, layer: what is being processed.
        progress: ``progress(fraction 0..1, message)``; raises :class:`StageAborted` if the job was
            cancelled meanwhile.
    """

    inputs: dict[str, Path]
    artifacts: dict[str, dict]
    params: dict[str, Any]
    out: Path
    session_id: int
    layer: int
    progress: Callable[[float, str], None]


@dataclasses.dataclass(frozen=True)
class Stage:
    name: str
    produces: str
    applies: Callable[[int], bool]
    inputs: Callable[[PlanContext], dict[str, Artifact] | None]
    params: Callable[[ServiceSettings], dict[str, Any]]
    run: Callable[[StageRun], dict[str, Any]]
    version: int = 1
    description: str = ""


class PlanContext:
    """Looks up the artifacts a stage needs for one scan (see :data:`STAGES`).

    A Rotation belongs to its scan.  An artifact a stage makes belongs to its inputs: the one for
    this scan is the artifact made from this scan's current inputs with the current parameters
    (so an identical rotation uploaded again, or a scan re-run, finds the same artifact).
    """

    def __init__(self, db: Session, scan: Scan, settings: ServiceSettings):
        self.db = db
        self.scan = scan
        self.settings = settings
        self.layer = scan.layer
        self.session_id = scan.session_id

    def current_scan(self, layer: int) -> Scan | None:
        """The newest scan of ``layer`` in this session that has not failed (this scan for its own layer)."""
        if layer == self.scan.layer:
            return self.scan
        return self.db.scalar(
            sa.select(Scan).where(Scan.session_id == self.session_id, Scan.layer == layer, Scan.state.in_(("processing", "ready")))
            .order_by(Scan.version.desc()).limit(1)
        )  # fmt: skip

    def artifact(self, kind: str, layer: int | None = None) -> Artifact | None:
        """The artifact of ``kind`` for the current scan of ``layer`` (default: this scan's), or None."""
        scan = self.current_scan(self.layer if layer is None else layer)
        if scan is None:
            return None
        producer = next((st for st in STAGES if st.produces == kind and st.applies(scan.layer)), None)
        if producer is None:
            return self.db.scalar(sa.select(Artifact).where(Artifact.scan_id == scan.id, Artifact.kind == kind).order_by(Artifact.version.desc()).limit(1))
        ctx = self if scan is self.scan else PlanContext(self.db, scan, self.settings)
        inputs = producer.inputs(ctx)
        if inputs is None:
            return None
        key = inputs_key(producer, inputs, producer.params(self.settings))
        return self.db.scalar(sa.select(Artifact).where(Artifact.session_id == scan.session_id, Artifact.layer == scan.layer, Artifact.kind == kind, Artifact.inputs_key == key))

    def all(self) -> dict[str, Artifact]:
        """kind -> artifact, for the rotation and every stage that applies to this scan's layer (those that exist)."""
        out = {}
        for kind in ["rotation", *[st.produces for st in STAGES if st.applies(self.layer)]]:
            a = self.artifact(kind)
            if a is not None:
                out[kind] = a
        return out

    @staticmethod
    def need(**artifacts: Artifact | None) -> dict[str, Artifact] | None:
        """The inputs if all exist, else None (the stage waits)."""
        if any(a is None for a in artifacts.values()):
            return None
        return dict(artifacts)  # type: ignore[arg-type]


def inputs_key(stage: Stage, inputs: dict[str, Artifact], params: dict[str, Any]) -> str:
    doc = {"stage": stage.name, "version": stage.version, "inputs": {k: a.content_hash for k, a in sorted(inputs.items())}, "params": params}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


# --- fuse: a Rotation becomes a Scan mesh -------------------------------------------------------


def _fuse_params(s: ServiceSettings) -> dict[str, Any]:
    return {"voxel_size": s.fusion_voxel_size, "frame_step": s.fusion_frame_step, "icp_every": s.fusion_icp_every, "target_vertices": s.fusion_target_vertices}


def _run_fuse(run: StageRun) -> dict[str, Any]:
    """pipeline.fusion on the rotation; writes ``scan.ply`` and ``scan.json``.

    The camera pose comes from the rotation (the virtual camera knows it); a rotation without one
    uses the axis calibration recorded in it at capture time.
    """
    import numpy as np

    from pipeline.calibration import AxisCalibration
    from pipeline.fusion import FusionSettings, fuse_rotation, write_scan
    from pipeline.rotation import RotationError, read_rotation

    folder = run.inputs["rotation"]
    T = None
    manifest = folder / "manifest.json"
    if manifest.exists():
        try:
            m = json.loads(manifest.read_text())
        except json.JSONDecodeError as e:
            raise StageInputError(f"rotation manifest is not valid JSON: {e}") from None
        if m.get("camera_to_turntable") is None and isinstance(m.get("axis"), dict):
            try:
                T = np.linalg.inv(AxisCalibration.from_dict(m["axis"]).camera_to_turntable())
            except (KeyError, TypeError, ValueError) as e:
                raise StageInputError(f"the axis calibration recorded in the rotation is malformed: {e}") from None
    try:
        rotation = read_rotation(folder, camera_to_turntable=T)
    except RotationError as e:
        raise StageInputError(str(e).replace(str(folder), "rotation")) from None
    settings = dataclasses.replace(FusionSettings(), **run.params)
    n = len(rotation)
    run.progress(0.0, f"fusing {n} frames")
    done = {"i": 0}

    def on_frame(i: int, total: int) -> None:
        done["i"] = i
        if i % 5 == 0 or i == total:
            run.progress(0.9 * i / total, f"fused {i} of {total} frames")

    try:
        scan = fuse_rotation(rotation, settings, progress=on_frame)
    except RotationError as e:
        raise StageInputError(str(e).replace(str(folder), "rotation")) from None
    run.progress(0.95, "writing the mesh")
    meta = write_scan(scan, run.out / "scan.ply", {"rotation": run.artifacts["rotation"]})
    return {
        "vertices": meta["vertices"],
        "faces": int(len(scan.faces)),
        "frames_integrated": meta["frames_integrated"],
        "loop_drift_deg": meta["loop_drift_deg"],
        "warnings": meta["warnings"],
        "files": {"mesh": "scan.ply", "meta": "scan.json"},
    }


# --- fit: the naked scan (layer 0) becomes a fitted, rigged body ------------------------------


def _run_fit(run: StageRun) -> dict[str, Any]:
    """pipeline.body.fit + rig on the layer-0 scan; writes the body folder (station.body):
    ``rigged.glb``, ``rigged.npz``, ``fitted.ply``, ``fit.json``."""
    import shutil

    from pipeline.body.fit import FitError
    from station.body import fit_scan_file

    run.progress(0.0, "fitting the body model to the naked scan")
    names = {"1a": 0.1, "1": 0.3, "2": 0.6}

    def on_step(p: dict) -> None:
        base = names.get(p["stage"], 0.0)
        run.progress(base + 0.3 * p["iteration"] / max(p["of"], 1), f"fit stage {p['stage']}: iteration {p['iteration']} of {p['of']}")

    body = run.out / "body"
    try:
        doc = fit_scan_file(run.inputs["scan"] / "scan.ply", body, progress=on_step)
    except FitError as e:
        raise StageInputError(str(e)) from None
    for f in body.iterdir():  # the artifact is the folder's files, flat
        shutil.move(str(f), run.out / f.name)
    body.rmdir()
    return {
        "residuals": doc["residuals"],
        "measurements_mm": {k: v for k, v in doc["measurements"].items() if k.endswith("_mm")},
        "fit_seconds": doc["fit_seconds"],
        "rig_seconds": doc["rig_seconds"],
        "warnings": doc["warnings"],
        "files": {"rigged_glb": "rigged.glb", "rigged": "rigged.npz", "fitted": "fitted.ply", "fit": "fit.json"},
    }


STAGES: list[Stage] = [
    Stage(
        "fuse",
        produces="scan",
        applies=lambda layer: True,
        inputs=lambda ctx: ctx.need(rotation=ctx.artifact("rotation")),
        params=_fuse_params,
        run=_run_fuse,
        description="TSDF fusion of the rotation into a clean, coloured mesh in the turntable frame (pipeline.fusion).",
    ),
    Stage(
        "fit",
        produces="body",
        applies=lambda layer: layer == 0,
        inputs=lambda ctx: ctx.need(scan=ctx.artifact("scan")),
        params=lambda s: {},
        run=_run_fit,
        description="Fit the body model to the naked scan (Eq. 4), rig the scan, measure the body (pipeline.body.fit, rig, measure).",
    ),
]


def stage(name: str) -> Stage:
    for s in STAGES:
        if s.name == name:
            return s
    raise KeyError(f"no stage {name!r}; stages: {', '.join(s.name for s in STAGES)}")
