"""The processing stages that follow a capture, as a list; the planner turns them into jobs.

A stage is a function from input artifacts to one output artifact (a folder of files), with:

- ``name``: the job kind (``fuse``);
- ``produces``: the artifact kind it writes (``scan``);
- ``applies(layer)``: the layers it runs on (``fit`` will be ``layer == 0``, ``extract`` ``layer >= 1``);
- ``inputs(ctx)``: the artifacts it needs, looked up through :class:`PlanContext` (this scan's
  ``rotation``; later the body ``fit`` made from layer 0, the garments of the layers below), or
  ``None`` while one of them does not exist yet -- the stage waits, and is planned again whenever
  an artifact of the session is made;
- ``params(settings)``: the settings that change its result (voxel size, ...); ``scan_params(scan)``
  adds what the scan itself says (the garment type a layer was captured with);
- ``run(run)``: does the work in ``run.out`` (a staging folder) and returns a small summary dict
  stored with the artifact.  Raise :class:`StageInputError` for inputs that can never work (no
  retry); anything else is retried up to ``job_max_attempts``.

Idempotency: a job's ``inputs_key`` is the SHA-256 of (stage name, stage version, each input's
content hash, params).  An artifact records the key it was made from, unique per (session, layer,
kind, key): the same inputs give the same artifact version, never a duplicate, however often the
job runs, is retried or is re-run.

Beside :data:`STAGES` (planned for every scan), :data:`ON_DEMAND` holds the stages that are
planned elsewhere: ``correct`` (a reviewer's painted labels re-extract a garment: a new
``garment`` version, planned by ``POST .../segmentation``), ``dress`` (the dressed character,
planned by :func:`station.service.jobs.plan_session` once every planned layer is approved) and
``animate`` (the dressed character driven by a motion clip in one or more modes, planned by
``POST /sessions/{id}/animations``).

The garment of a layer *below* the one being extracted is the version a reviewer approved
(:meth:`PlanContext.approved_garment`): a garment layer waits for the approval of the layer
under it, and a correction approved there re-plans the layers above.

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

from pipeline.progress import part
from station.service.models import SCAN_LIVE, Artifact, Scan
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
    announce: str = ""  # an event type published (with the artifact) when the stage makes a new artifact
    scan_params: Callable[[Scan], dict[str, Any]] | None = None  # parameters from the scan itself (the garment type)
    fails_scan: bool = True  # a job failed for good fails its scan (not so for a correction or the character)

    def params_for(self, settings: ServiceSettings, scan: Scan) -> dict[str, Any]:
        """The parameters the stage runs with on ``scan`` (part of its inputs key)."""
        out = dict(self.params(settings))
        if self.scan_params is not None:
            out |= self.scan_params(scan)
        return out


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
            sa.select(Scan).where(Scan.session_id == self.session_id, Scan.layer == layer, Scan.state.in_(SCAN_LIVE))
            .order_by(Scan.version.desc()).limit(1)
        )  # fmt: skip

    def artifact(self, kind: str, layer: int | None = None) -> Artifact | None:
        """The artifact of ``kind`` for the current scan of ``layer`` (default: this scan's), or None."""
        scan = self.current_scan(self.layer if layer is None else layer)
        if scan is None:
            return None
        producer = next((st for st in STAGES if st.produces == kind and st.applies(scan.layer)), None)
        if producer is None:
            return self.db.scalar(
                sa.select(Artifact)
                .where(Artifact.scan_id == scan.id, Artifact.kind == kind)
                .order_by(Artifact.version.desc())
                .limit(1)
            )
        ctx = self if scan is self.scan else PlanContext(self.db, scan, self.settings)
        inputs = producer.inputs(ctx)
        if inputs is None:
            return None
        key = inputs_key(producer, inputs, producer.params_for(self.settings, scan))
        return self.db.scalar(
            sa.select(Artifact).where(
                Artifact.session_id == scan.session_id,
                Artifact.layer == scan.layer,
                Artifact.kind == kind,
                Artifact.inputs_key == key,
            )
        )

    def approved_garment(self, layer: int) -> Artifact | None:
        """The garment version a reviewer approved for the current scan of ``layer``, or None."""
        scan = self.current_scan(layer)
        if scan is None or scan.state != "approved" or scan.approved_artifact_id is None:
            return None
        a = self.db.get(Artifact, scan.approved_artifact_id)
        return a if a is not None and a.kind == "garment" else None

    def current_garment(self, layer: int | None = None) -> Artifact | None:
        """The garment under review for the current scan of ``layer``: the approved version if
        there is one, else the newest of the extracted one and the corrections made from it."""
        layer = self.layer if layer is None else layer
        approved = self.approved_garment(layer)
        if approved is not None:
            return approved
        root = self.artifact("garment", layer=layer)
        if root is None:
            return None
        rows = self.db.scalars(sa.select(Artifact).where(Artifact.session_id == self.session_id, Artifact.layer == layer, Artifact.kind == "garment",
                                                         Artifact.version > root.version).order_by(Artifact.version.desc()))  # fmt: skip
        for a in rows:
            if (a.meta or {}).get("root_artifact_id") == root.id:
                return a
        return root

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
    doc = {
        "stage": stage.name,
        "version": stage.version,
        "inputs": {k: a.content_hash for k, a in sorted(inputs.items())},
        "params": params,
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


# --- fuse: a Rotation becomes a Scan mesh -------------------------------------------------------


def fuse_params(s: ServiceSettings) -> dict[str, Any]:
    """The fusion settings the fuse stage runs with (part of its inputs key; the booth's live fusion uses the same)."""
    return {
        "voxel_size": s.fusion_voxel_size,
        "frame_step": s.fusion_frame_step,
        "icp_every": s.fusion_icp_every,
        "target_vertices": s.fusion_target_vertices,
    }


def _run_fuse(run: StageRun) -> dict[str, Any]:
    """pipeline.fusion on the rotation; writes ``scan.ply`` and ``scan.json``.

    The camera pose comes from the rotation (:func:`pipeline.formats.rotation.read_rotation` decides: its
    own pose, else the axis calibration recorded in it at capture); a rotation with neither (an
    upload from a real camera) uses the calibration that was active when it was planned
    (``params["axis"]``, part of the job's inputs key).
    """
    from pipeline.formats.calibration import calibration_from_document
    from pipeline.fusion import FusionSettings, fuse_rotation, write_scan
    from pipeline.formats.rotation import RotationError, read_rotation

    folder = run.inputs["rotation"]
    params = dict(run.params)
    axis_doc = params.pop("axis", None)
    try:
        rotation = read_rotation(folder)
    except RotationError as e:
        if axis_doc is None:
            raise StageInputError(str(e).replace(str(folder), "rotation")) from None
        try:
            rotation = read_rotation(folder, axis=calibration_from_document(axis_doc))
        except (RotationError, ValueError) as e2:
            raise StageInputError(str(e2).replace(str(folder), "rotation")) from None
    settings = dataclasses.replace(FusionSettings(), **params)
    try:
        # Writing the mesh takes milliseconds: the fusion is the job's whole 0..1.
        scan = fuse_rotation(rotation, settings, progress=part(run.progress, 0.0, 0.995))
    except RotationError as e:
        raise StageInputError(str(e).replace(str(folder), "rotation")) from None
    run.progress(0.995, "writing the mesh")
    meta = write_scan(
        scan, run.out / "scan.ply", {"rotation": run.artifacts["rotation"], "camera_pose": rotation.pose_source}
    )
    return fuse_summary(meta, int(len(scan.faces)))


def fuse_summary(meta: dict[str, Any], faces: int) -> dict[str, Any]:
    """The scan artifact's summary from the metadata ``write_scan`` wrote (the fuse job, or the
    booth's live fusion, which also says how much it fused during the turn)."""
    return {
        "vertices": meta["vertices"],
        "faces": faces,
        "frames_integrated": meta["frames_integrated"],
        "loop_drift_deg": meta["loop_drift_deg"],
        "warnings": meta["warnings"],
        **({"camera_pose": meta["camera_pose"]} if "camera_pose" in meta else {}),
        **({"live": meta["live"]} if "live" in meta else {}),
        "files": {"mesh": "scan.ply", "meta": "scan.json"},
    }


# --- fit: the naked scan (layer 0) becomes a fitted, rigged body ------------------------------


def _run_fit(run: StageRun) -> dict[str, Any]:
    """pipeline.body.fit + rig on the layer-0 scan; writes the body folder (station.body):
    ``rigged.glb``, ``rigged.npz``, ``fitted.ply``, ``fit.json``."""
    import shutil

    from pipeline.body.fit import FitError
    from station.body import FitAttemptError, fit_scan_file

    run.progress(0.0, "fitting the body model to the naked scan")
    body = run.out / "body"
    try:
        doc = fit_scan_file(run.inputs["scan"] / "scan.ply", body, progress=run.progress)
    except FitAttemptError as e:
        # The job's folder is removed on failure: the attempt moves to the artifacts folder
        # (run.out is artifacts/.staging/<job>), one per session, the newest kept.
        kept = run.out.parent.parent / "fit-attempts" / f"session-{run.session_id}-layer-{run.layer}"
        shutil.rmtree(kept, ignore_errors=True)
        kept.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(e.attempt_dir), kept)
        raise StageInputError(f"{e.reason} The best attempt (fitted.ply, fit.json with the residual per vertex) is kept in "
                              f"fit-attempts/{kept.name}/ under the station's artifacts folder.") from None  # fmt: skip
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
        "files": {
            "rigged_glb": "rigged.glb",
            "rigged": "rigged.npz",
            "fitted": "fitted.ply",
            "detailed": "detailed.ply",
            "fit": "fit.json",
        },
    }


# --- extract: a garment layer's scan becomes a GarmentLayer (layer >= 1) -----------------------


def _extract_inputs(ctx: PlanContext) -> dict[str, Artifact] | None:
    below = {f"garment_{k}": ctx.approved_garment(k) for k in range(1, ctx.layer)}
    return ctx.need(scan=ctx.artifact("scan"), body=ctx.artifact("body", layer=0), **below)


def _garment_type(run: StageRun) -> str:
    return str(run.params.get("garment") or "")


def _flatten(folder: Path, out: Path) -> None:
    """Move a written folder's files into the artifact folder (the artifact is its files, flat)."""
    import shutil

    for f in folder.iterdir():
        shutil.move(str(f), out / f.name)
    folder.rmdir()


# The extraction's share of an extract job's time, the quad remesh for the review the rest (a
# FAST t-shirt scan here: 10.2 and 9.4 s on a busy machine, 4.0 and 3.6 s idle); the
# re-extraction's share of a correct job's (1.0 of 1.15 s).
EXTRACT_SHARE = 0.52
CORRECT_SHARE = 0.85


def _paint(run: StageRun, layer_dir: Path) -> dict[str, Any]:
    """The quad paint mesh the review shows, beside the layer's files (``paint.npz``, ``paint.ply``)."""
    from station.garments import paint_mesh_files

    run.progress(EXTRACT_SHARE, "quad remesh of the scan for the review's painting (Instant Meshes)")
    doc = paint_mesh_files(
        layer_dir, run.out / "paint.npz", target_vertices=int(run.params.get("paint_vertices", 8000))
    )
    return {k: doc[k] for k in ("vertices", "quads", "garment_vertices")}


def _repaint(base_paint: Path, layer_dir: Path, out: Path) -> dict[str, Any]:
    """The base version's paint mesh with the corrected layer's labels (as ``paint_mesh`` labels
    it: each paint vertex takes its nearest scan vertex's): the same vertices and quads in every
    version, so the reviewer's brush strokes keep their meaning."""
    import numpy as np
    import trimesh
    from scipy.spatial import cKDTree

    from pipeline.garments.remesh import PaintMesh
    from pipeline.formats.garment_layer import load_layer_dir

    base = PaintMesh.load(base_paint)
    _, scan, _ = load_layer_dir(layer_dir)
    labels = np.load(layer_dir / "labels.npy").astype(np.int8)
    _, nearest = cKDTree(np.asarray(scan.vertices)).query(base.vertices)
    paint = PaintMesh(base.vertices, base.faces, base.quads, labels[nearest])
    paint.save(out / "paint.npz")
    colors = np.where(paint.labels[:, None] > 0, [242, 89, 26], [199, 199, 199]).astype(np.uint8)
    trimesh.Trimesh(paint.vertices, paint.faces, vertex_colors=colors, process=False).export(out / "paint.ply")
    return {
        "vertices": int(len(paint.vertices)),
        "quads": int(len(paint.quads)),
        "garment_vertices": int(paint.labels.sum()),
    }


_LAYER_FILES = {"mesh": "garment.ply", "layer_doc": "layer.json", "labels": "labels.npy", "layer": "layer.npz", "scan": "scan.npz",
                "preview": "preview.png", "paint": "paint.npz", "paint_mesh": "paint.ply"}  # fmt: skip


def _layer_summary(doc: dict, paint: dict) -> dict[str, Any]:
    return {
        "garment": doc.get("type"), "index": doc.get("index"), "layer_version": doc.get("version"), "confidence": doc.get("confidence"),
        "garment_vertices": doc.get("garment_vertices"), "free_vertices": doc.get("free_vertices"), "warnings": doc.get("warnings", []),
        "paint": paint, "files": dict(_LAYER_FILES),
    }  # fmt: skip


def _extraction_errors():
    try:
        from pipeline.garments.align import AlignError
        from pipeline.garments.segment import NoNewGarment
    except ImportError as e:
        raise StageInputError(
            f"garment extraction is not available in this installation ({e}): update the station"
        ) from None
    return (AlignError, NoNewGarment, FileNotFoundError, ValueError)


def _run_extract(run: StageRun) -> dict[str, Any]:
    """station.garments.extract_garment_files on this scan, the layer-0 body and the approved
    layers below; writes the layer folder (``layer.json``, ``garment.ply``, ``labels.npy``,
    ``layer.npz``, ``scan.npz``, ``preview.png``) and the review's quad mesh (``paint.npz``)."""
    errors = _extraction_errors()
    from station.garments import extract_garment_files

    garment = _garment_type(run)
    if not garment:
        raise StageInputError(
            f"layer {run.layer} has no garment type: set it in the session's plan (PATCH the session's garments) and reprocess the scan"
        )
    under = [run.inputs[f"garment_{k}"] for k in range(1, run.layer)]
    run.progress(0.0, f"aligning the body and cutting the {garment} from layer {run.layer}")
    layer_dir = run.out / "layer"
    try:
        doc = extract_garment_files(run.inputs["body"], run.inputs["scan"] / "scan.ply", garment, under, layer_dir,
                                    progress=part(run.progress, 0.0, EXTRACT_SHARE))  # fmt: skip
        paint = _paint(run, layer_dir)
    except errors as e:
        raise StageInputError(f"{type(e).__name__}: {e}".replace(str(run.out), "the layer")) from None
    _flatten(layer_dir, run.out)
    return _layer_summary(doc, paint)


def _run_correct(run: StageRun) -> dict[str, Any]:
    """station.garments.apply_correction_files: the reviewer's labels (painted on the base
    version's quad mesh) re-extract the garment into a new layer folder; the base is untouched."""
    import numpy as np

    errors = _extraction_errors()
    from station.garments import apply_correction_files

    base = run.inputs["garment"]
    painted = np.load(run.inputs["correction"] / "painted.npy")
    run.progress(0.0, f"re-extracting with {int(painted.sum())} of {len(painted)} paint vertices marked garment")
    layer_dir = run.out / "layer"
    try:
        doc = apply_correction_files(run.inputs["body"], base, base / "paint.npz", painted, layer_dir,
                                     progress=part(run.progress, 0.0, CORRECT_SHARE))  # fmt: skip
        run.progress(CORRECT_SHARE, "the new labels on the review's paint mesh; what was kept of the painting")
        paint = _repaint(base / "paint.npz", layer_dir, run.out)
        outcome = _outcome(base / "paint.npz", painted, run.out / "paint.npz") | {
            "base_version": run.artifacts["garment"].get("version")
        }
    except errors as e:
        raise StageInputError(f"{type(e).__name__}: {e}".replace(str(run.out), "the layer")) from None
    _flatten(layer_dir, run.out)
    out = _layer_summary(doc, paint)
    out |= {"root_artifact_id": run.params["root_artifact_id"], "corrected_from": run.artifacts["garment"]["id"],
            "correction": doc.get("correction", {}) | {"outcome": outcome}, "correction_artifact_id": run.artifacts["correction"]["id"]}  # fmt: skip
    return out


def _outcome(base_paint: Path, painted, new_paint: Path) -> dict[str, Any]:
    """pipeline.garments.remesh.correction_outcome of a correction: what was kept of the painting and why not the rest."""
    from pipeline.garments.remesh import PaintMesh, correction_outcome
    from pipeline.garments.segment import SegmentSettings

    base, new = PaintMesh.load(base_paint), PaintMesh.load(new_paint)
    return correction_outcome(base.faces, base.labels, painted, new.labels, SegmentSettings().min_hole_area)


def _run_dress(run: StageRun) -> dict[str, Any]:
    """station.garments.dress_files: the rigged body and the approved layers stacked (Eq. 7);
    writes a CHARACTER_DIR (``pipeline.formats.character``) with ``preview.png``."""
    from station.garments import dress_files

    layers = sorted((k for k in run.inputs if k.startswith("garment_")), key=lambda k: int(k.split("_")[1]))
    run.progress(0.0, f"stacking {len(layers)} layer(s) on the body")
    out = run.out / "character"
    try:
        doc = dress_files(run.inputs["body"], [run.inputs[k] for k in layers], out, progress=run.progress)
    except (FileNotFoundError, ValueError) as e:
        raise StageInputError(f"{type(e).__name__}: {e}".replace(str(run.out), "the character")) from None
    _flatten(out, run.out)
    files = {"doc": "character.json", "body": "body.npz", "mesh": "body.ply", "preview": "preview.png"}
    files |= {f"layer_{d['index']}": f"layer_{d['index']}_{d['type']}.ply" for d in doc["inputs"]["layers"]}
    return {"layers": [{"index": d["index"], "type": d["type"], "artifact_id": run.artifacts[f"garment_{d['index']}"]["id"]} for d in doc["inputs"]["layers"]],
            "penetrating_vertices": doc.get("penetrating_vertices"), "files": files}  # fmt: skip


ANIMATION_MODES = ("lbs", "physics", "blend")  # the order the bakes run and the preview shows them


def _run_animate(run: StageRun) -> dict[str, Any]:
    """pipeline.animation on the session's dressed character and a motion clip: the clip is read
    and retargeted once, the garment and physics weights computed once, then one bake per mode
    (``lbs``, ``physics``, ``blend``: Eq. 8 with the ``weights`` physics weights), each written as
    an Animation folder ``MODE/`` (``animation.json``, ``animation.npz``, ``animation.glb``, what
    ``station export`` reads and a browser plays).

    Params: ``modes`` (a subset of :data:`ANIMATION_MODES`, in that order), ``seconds`` (the
    stretch of the clip from its start, seconds), ``weights`` (smooth or paper), ``fps``
    (animation and simulation rate), ``clip_name`` (for messages).
    """
    from pipeline.animation import SimSettings
    from pipeline.formats.animation import save_animation
    from pipeline.animation.bake import animate, prepare, resample_motion
    from pipeline.animation.export_gltf import write_preview
    from pipeline.body.model import BodyModel
    from pipeline.formats.character import load_character
    from pipeline.mocap import read_bvh, retarget

    modes = [m for m in ANIMATION_MODES if m in run.params["modes"]]
    name = str(run.params.get("clip_name") or "the clip")
    run.progress(0.0, "reading the dressed character and the clip")
    try:
        character = load_character(run.inputs["character"])
    except (FileNotFoundError, ValueError) as e:
        raise StageInputError(
            f"the dressed character cannot be read: {e}".replace(str(run.inputs["character"]), "character")
        ) from None
    character.name = f"session_{run.session_id}"
    model = BodyModel.load()
    clip_path = run.inputs["clip"] / "clip.bvh"
    try:
        clip = read_bvh(clip_path)
        motion = retarget(clip, model, betas=character.body.betas)
    except ValueError as e:  # BVHError, RetargetError and the unit and axis checks
        raise StageInputError(str(e).replace(str(clip_path), name)) from None
    settings = SimSettings(fps=float(run.params["fps"]))
    poses, root = resample_motion(
        motion.poses, motion.root_translation, motion.fps, settings.fps, run.params["seconds"]
    )
    run.progress(0.03, f"skin and physics weights for {len(character.layers)} layer(s)")
    rig = prepare(character, model, run.params["weights"])
    info = {
        "clip": name,
        "clip_fps": motion.fps,
        "clip_frames": motion.n_frames,
        "retarget_warnings": list(motion.report.warnings),
    }
    per_mode: dict[str, Any] = {}
    n = len(poses)
    for k, mode in enumerate(modes):

        def on_frame(i: int, total: int, k: int = k, mode: str = mode) -> None:
            run.progress(0.05 + 0.93 * (k + i / total) / len(modes), f"{mode}: frame {i} of {total}")

        run.progress(
            0.05 + 0.93 * k / len(modes),
            f"{mode}: {'warming the cloth up' if mode != 'lbs' and character.layers else 'skinning'} ({n} frames to bake)",
        )
        anim = animate(
            character,
            poses,
            root,
            mode=mode,
            weighting=run.params["weights"],
            settings=settings,
            model=model,
            rig=rig,
            info=info,
            progress=on_frame,
        )
        # The glb is the browser's preview (quantised, within 1 mm, <= 5 MB per second); the
        # full-resolution export comes from animation.npz with `station export`.
        save_animation(anim, run.out / mode, gltf=False)
        preview = write_preview(anim, run.out / mode / "animation.glb", name=character.name)
        m, t = anim.info.get("metrics", {}), anim.info["timings"]
        per_mode[mode] = {
            "files": {"glb": f"{mode}/animation.glb", "doc": f"{mode}/animation.json", "data": f"{mode}/animation.npz"},
            "preview": {k: preview[k] for k in ("bytes", "mb_per_second", "within_budget", "frame_step", "frames", "garment_vertices", "of_garment_vertices",
                                                "position_error_max_m", "surface_error_p99_m", "surface_error_max_m", "between_keys_error_max_m")},  # fmt: skip
            "ms_per_frame": round(t["ms_per_frame_median"], 2),
            **{key: m[key] for key in ("penetrating_fraction_max", "in_body_fraction_max", "behind_layer_fraction_max", "edge_strain_mean", "edge_strain_max", "edge_strain_median", "edge_strain_p99_max") if key in m},
        }  # fmt: skip
    return {
        "clip": name, "clip_artifact_id": run.artifacts["clip"]["id"], "character_artifact_id": run.artifacts["character"]["id"],
        "modes": modes, "weights": run.params["weights"], "fps": settings.fps, "frames": n, "seconds": (n - 1) / settings.fps,
        "layers": [{"index": i, "type": L.type, "vertices": int(len(L.vertices))} for i, L in enumerate(character.layers, start=1)],
        "body_vertices": int(len(character.body.vertices)), "per_mode": per_mode, "warnings": list(motion.report.warnings),
        "files": {mode: per_mode[mode]["files"]["glb"] for mode in modes},
    }  # fmt: skip


def _extract_params(s: ServiceSettings) -> dict[str, Any]:
    return {"paint_vertices": 8000}


FUSE = Stage(
    "fuse",
    produces="scan",
    applies=lambda layer: True,
    inputs=lambda ctx: ctx.need(rotation=ctx.artifact("rotation")),
    params=fuse_params,
    scan_params=lambda scan: {"axis": scan.capture["axis"]} if (scan.capture or {}).get("axis") else {},
    run=_run_fuse,
    description="TSDF fusion of the rotation into a clean, coloured mesh in the turntable frame (pipeline.fusion); "
    "done by the booth's live fusion during the capture when that is on, else by a worker.",
)

STAGES: list[Stage] = [
    FUSE,
    Stage(
        "fit",
        produces="body",
        applies=lambda layer: layer == 0,
        inputs=lambda ctx: ctx.need(scan=ctx.artifact("scan")),
        params=lambda s: {},
        run=_run_fit,
        description="Fit the body model to the naked scan (Eq. 4), rig the scan, measure the body (pipeline.body.fit, rig, measure).",
    ),
    Stage(
        "extract",
        produces="garment",
        applies=lambda layer: layer >= 1,
        inputs=_extract_inputs,
        params=_extract_params,
        scan_params=lambda scan: {"garment": scan.garment},
        run=_run_extract,
        description="Align the body to the garment layer's scan (Eq. 5-6), segment the new garment, skin it; its quad mesh for the review (station.garments).",
    ),
]

CORRECT = Stage(
    "correct",
    produces="garment",
    applies=lambda layer: layer >= 1,
    inputs=lambda ctx: None,  # planned by the review route, not by the planner
    params=lambda s: {},
    run=_run_correct,
    fails_scan=False,
    description="Re-extract a garment from a reviewer's painted labels: a new garment version (station.garments.apply_correction_files).",
)

DRESS = Stage(
    "dress",
    produces="character",
    applies=lambda layer: False,  # planned per session by station.service.jobs.plan_session
    inputs=lambda ctx: None,
    params=lambda s: {},
    run=_run_dress,
    fails_scan=False,
    description="Stack the approved garment layers on the rigged body (Eq. 7): the dressed character (station.garments.dress_files).",
    announce="character.ready",
)

ANIMATE = Stage(
    "animate",
    produces="animation",
    applies=lambda layer: False,  # planned by POST /sessions/{id}/animations
    inputs=lambda ctx: None,
    params=lambda s: {},
    run=_run_animate,
    fails_scan=False,
    description="Drive the dressed character with a motion clip: skinning, cloth simulation and their blend (Eq. 8-9), one Animation and glTF per mode (pipeline.animation).",
    announce="animation.ready",
)

ON_DEMAND: list[Stage] = [CORRECT, DRESS, ANIMATE]


def stage(name: str) -> Stage:
    for s in (*STAGES, *ON_DEMAND):
        if s.name == name:
            return s
    raise KeyError(f"no stage {name!r}; stages: {', '.join(s.name for s in (*STAGES, *ON_DEMAND))}")
