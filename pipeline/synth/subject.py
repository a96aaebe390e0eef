"""Virtual subjects: a body and an ordered stack of garments, with exact ground truth per scan.

A subject is scanned once naked (scan 0) and once after each garment is put on (scan k wears
garments 1..k).  Between scans the person breathes and shifts a little, so every scan has its own
posed body; the garments are rebuilt over it from the same seed, so their shape follows.

Frame: the turntable frame, metres, +Y up along the rotation axis, origin at the platter centre on
its top surface; the subject stands on it facing +Z.

On disk (:func:`write_subject`)::

    OUT_DIR/manifest.json             seed, body, garments, per-scan pose, file index
    OUT_DIR/scan_K/body.ply           posed body (model topology, vertex colours)
    OUT_DIR/scan_K/layer_I_TYPE.ply   garment I (1-based) as worn in scan K (vertex colours)
    OUT_DIR/scan_K/layer_I_free.npy   (N_I,) bool, the free (flared) part of garment I
    OUT_DIR/scan_K/covers.npy         (K, V) bool, which body vertices garment 1..K covers
    OUT_DIR/scan_K/labels.npy         (V,) int8, outermost garment over each body vertex (0 = skin)
    OUT_DIR/preview.png               front / side / back of every scan (optional)
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import trimesh

from pipeline.body.model import BodyModel, load_heldout
from pipeline.synth.garments import Garment, GarmentType, OuterSurface, body_frame, check_order, make_garment
from pipeline.folders import staged_folder

SUBJECT_KIND = "layerscan.virtual_subject"

SKIN_TONES = np.array(
    [[0.96, 0.80, 0.69], [0.89, 0.68, 0.55], [0.78, 0.57, 0.44], [0.55, 0.38, 0.26], [0.36, 0.24, 0.17]]
)
PALETTE = np.array(
    [[0.80, 0.15, 0.15], [0.15, 0.35, 0.75], [0.95, 0.75, 0.15], [0.20, 0.55, 0.30], [0.55, 0.25, 0.60],
     [0.90, 0.90, 0.88], [0.15, 0.15, 0.18], [0.85, 0.45, 0.15], [0.40, 0.60, 0.85], [0.55, 0.45, 0.35]]
)  # fmt: skip


@dataclasses.dataclass
class ScanTruth:
    """Ground truth of one scan.

    Attributes:
        layer: scan index (0 = naked, k = wearing garments 1..k).
        body: (V, 3) posed body vertices.
        joints: (J, 3) posed joint positions.
        pose: (J, 3) axis-angle joint rotations (bone frames), radians.
        breathing: torso offset along the normal, metres.
        garments: the k garments worn, innermost first.
    """

    layer: int
    body: np.ndarray
    joints: np.ndarray
    pose: np.ndarray
    breathing: float
    garments: list[Garment]

    def covers(self, n_vertices: int) -> np.ndarray:
        """(k, V) bool: body vertices covered by each worn garment."""
        return np.array([g.covers for g in self.garments], dtype=bool).reshape(len(self.garments), n_vertices)

    def labels(self, n_vertices: int) -> np.ndarray:
        """(V,) int8: 1-based index of the outermost garment over each body vertex, 0 = skin."""
        lab = np.zeros(n_vertices, dtype=np.int8)
        for i, g in enumerate(self.garments, start=1):
            lab[g.covers] = i
        return lab


@dataclasses.dataclass
class VirtualSubject:
    """A body, its garments and one :class:`ScanTruth` per scan."""

    seed: int
    body_source: str
    betas: np.ndarray | None
    rest_vertices: np.ndarray
    garment_types: list[GarmentType]
    skin_color: np.ndarray
    garment_colors: np.ndarray
    scans: list[ScanTruth]
    faces: np.ndarray


def _world_axis_pose(model: BodyModel, joint: str, axis: np.ndarray, angle: float) -> np.ndarray:
    """Axis-angle in joint's bone frame for a rotation by ``angle`` about a WORLD ``axis``."""
    j = model.joint_index(joint)
    return model.rest_rotations[j].T @ (np.asarray(axis, dtype=np.float64) * angle)


def _natural_pose(
    model: BodyModel, rng: np.random.Generator, spread: float, lean: float, twist: float, stance: float
) -> np.ndarray:
    """A-pose with the arms spread by ``spread`` (rad, + = away from the body), the legs apart by
    ``stance`` (rad per leg, as a booth asks: feet apart, thighs not touching) and a slight lean."""
    pose = np.zeros((model.n_joints, 3))
    z = np.array([0.0, 0.0, 1.0])
    pose[model.joint_index("thigh_l")] = _world_axis_pose(model, "thigh_l", z, stance)
    pose[model.joint_index("thigh_r")] = _world_axis_pose(model, "thigh_r", -z, stance)
    # Keep the feet flat: tilt the shins back by the same angle.
    pose[model.joint_index("calf_l")] = _world_axis_pose(model, "calf_l", -z, stance)
    pose[model.joint_index("calf_r")] = _world_axis_pose(model, "calf_r", z, stance)
    # Left arm is on +X: raising it away from the body is a rotation about +Z; the right about -Z.
    pose[model.joint_index("upperarm_l")] = _world_axis_pose(model, "upperarm_l", z, spread + rng.normal(0, 0.01))
    pose[model.joint_index("upperarm_r")] = _world_axis_pose(model, "upperarm_r", -z, spread + rng.normal(0, 0.01))
    pose[model.joint_index("spine_01")] = _world_axis_pose(model, "spine_01", np.array([1.0, 0.0, 0.0]), lean)
    pose[model.joint_index("spine_02")] = _world_axis_pose(model, "spine_02", np.array([0.0, 1.0, 0.0]), twist)
    return pose


def _breathe(model: BodyModel, vertices: np.ndarray, amount: float) -> np.ndarray:
    """Expand the chest and belly by ``amount`` metres along the normal (weighted by the spine bones)."""
    mesh = trimesh.Trimesh(vertices, model.faces, process=False)
    spine = [model.joint_index(n) for n in ("spine_01", "spine_02", "spine_03")]
    w = (np.isin(model.skin_indices, spine) * model.skin_weights).sum(1)
    return vertices + (amount * w)[:, None] * mesh.vertex_normals


def resolve_body(model: BodyModel, body: str, rng: np.random.Generator):
    """Rest vertices (V, 3) and betas (or None) for a body spec: ``random``, ``mean`` or ``heldout:N``."""
    if body == "random":
        betas = np.clip(rng.normal(0.0, 1.0, model.n_shape), -2.5, 2.5)
        return model.shape(betas), betas
    if body == "mean":
        return model.template.copy(), np.zeros(model.n_shape)
    if body.startswith("heldout:"):
        ho = load_heldout()
        try:
            i = int(body.split(":", 1)[1])
        except ValueError:
            raise ValueError(f"body {body!r}: expected heldout:N with N in 0..{len(ho['vertices']) - 1}") from None
        if not 0 <= i < len(ho["vertices"]):
            raise ValueError(
                f"body {body!r}: there are {len(ho['vertices'])} held-out bodies (0..{len(ho['vertices']) - 1})"
            )
        return ho["vertices"][i].astype(np.float64), None
    raise ValueError(f"body {body!r}: use 'random', 'mean' or 'heldout:N'")


def make_subject(
    seed: int,
    layers: list[str],
    body: str = "random",
    model: BodyModel | None = None,
) -> VirtualSubject:
    """Build a virtual subject.

    Args:
        seed: everything (shape, pose, breathing, colours, folds) follows from it.
        layers: garment names, innermost first (see :data:`pipeline.synth.garments.CATALOGUE`).
        body: ``random`` (drawn from the PCA model), ``mean``, or ``heldout:N`` (an anny body that
            was not in the PCA sample).
    Raises:
        ValueError: unknown garment or body, or an order that cannot be worn.
    """
    types = check_order(list(layers))
    model = model or BodyModel.load()
    rng = np.random.default_rng(seed)
    rest, betas = resolve_body(model, body, rng)
    rest_joints = model.mvc @ rest  # Eq. 1 on this body

    spread = rng.uniform(0.05, 0.25)  # radians wider than the rest A-pose; closer arms pinch the armpits
    stance = rng.uniform(0.04, 0.09)
    lean = rng.normal(0.0, 0.03)
    twist = rng.normal(0.0, 0.03)
    skin = SKIN_TONES[rng.integers(len(SKIN_TONES))]
    colors = PALETTE[rng.permutation(len(PALETTE))[: max(1, len(types))]]
    garment_seed = int(rng.integers(2**31))

    scans = []
    for k in range(len(types) + 1):
        # Small changes between scans: posture and breathing.
        pose = _natural_pose(
            model, rng, spread + rng.normal(0, 0.015), lean + rng.normal(0, 0.005), twist + rng.normal(0, 0.005), stance
        )
        breathing = float(rng.uniform(-0.004, 0.004))
        G = model.joint_transforms(pose, rest_joints)
        verts = model.skin(rest, model.skinning_matrices(G, rest_joints))
        verts = _breathe(model, verts, breathing)
        joints = G[:, :3, 3]
        frame = body_frame(model, verts, joints)
        worn: list[Garment] = []
        outer = OuterSurface.of_body(frame)
        for i, g in enumerate(types[:k]):
            # Same per-garment seed in every scan, so a garment keeps its folds between scans.
            grng = np.random.default_rng([garment_seed, i])
            garment, outer = make_garment(g, frame, worn, outer, grng, colors[i])
            worn.append(garment)
        scans.append(ScanTruth(layer=k, body=verts, joints=joints, pose=pose, breathing=breathing, garments=worn))
    return VirtualSubject(
        seed=seed,
        body_source=body,
        betas=betas,
        rest_vertices=rest,
        garment_types=types,
        skin_color=skin,
        garment_colors=colors,
        scans=scans,
        faces=model.faces,
    )


def _write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, color: np.ndarray) -> None:
    rgba = np.tile(np.r_[np.round(np.asarray(color) * 255), 255].astype(np.uint8), (len(vertices), 1))
    trimesh.Trimesh(vertices, faces, vertex_colors=rgba, process=False).export(path)


def write_subject(subject: VirtualSubject, out_dir: str | Path, preview: bool = True) -> dict:
    """Write the subject atomically (a temporary folder renamed into place); returns the manifest."""
    out_dir = Path(out_dir)
    with staged_folder(out_dir, "manifest.json", "subject") as tmp:
        V = len(subject.rest_vertices)
        scans = []
        for s in subject.scans:
            d = tmp / f"scan_{s.layer}"
            d.mkdir()
            _write_ply(d / "body.ply", s.body, subject.faces, subject.skin_color)
            files = {"body": f"scan_{s.layer}/body.ply", "layers": []}
            for i, g in enumerate(s.garments, start=1):
                name = f"layer_{i}_{g.type.name}.ply"
                _write_ply(d / name, g.vertices, g.faces, g.color)
                np.save(d / f"layer_{i}_free.npy", g.free)
                files["layers"].append(f"scan_{s.layer}/{name}")
            np.save(d / "covers.npy", s.covers(V))
            np.save(d / "labels.npy", s.labels(V))
            scans.append(
                {
                    "layer": s.layer,
                    "garments": [g.type.name for g in s.garments],
                    "breathing_m": s.breathing,
                    "pose_axis_angle": s.pose.round(6).tolist(),
                    "joints": s.joints.round(6).tolist(),
                    "files": files,
                }
            )
        manifest = {
            "kind": SUBJECT_KIND,
            "version": 1,
            "seed": subject.seed,
            "body": subject.body_source,
            "betas": None if subject.betas is None else np.round(subject.betas, 6).tolist(),
            "units": "metres",
            "axes": "+Y up (turntable axis), +Z front, origin at the platter centre on its top",
            "skin_color": subject.skin_color.tolist(),
            "garments": [
                {
                    "index": i,
                    "type": g.name,
                    "thickness_m": g.thickness,
                    "looseness_m": g.looseness,
                    "has_free_part": g.has_free_part,
                    "color": subject.garment_colors[i - 1].tolist(),
                }
                for i, g in enumerate(subject.garment_types, start=1)
            ],  # fmt: skip
            "scans": scans,
        }
        if preview:
            from pipeline.synth.preview import render_preview

            render_preview(subject, tmp / "preview.png")
            manifest["preview"] = "preview.png"
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


@dataclasses.dataclass
class SubjectScan:
    """One scan of a subject read back from disk: meshes with colours, for the virtual camera."""

    layer: int
    meshes: list[trimesh.Trimesh]  # body first, then garments innermost first
    names: list[str]
    labels: np.ndarray


def read_scan(subject_dir: str | Path, layer: int) -> SubjectScan:
    """Read scan ``layer`` of a subject folder written by :func:`write_subject`."""
    subject_dir = Path(subject_dir)
    mpath = subject_dir / "manifest.json"
    if not mpath.exists():
        raise FileNotFoundError(
            f"{subject_dir} is not a virtual subject (no manifest.json); create one with `station synth`"
        )
    manifest = json.loads(mpath.read_text())
    if manifest.get("kind") != SUBJECT_KIND:
        raise ValueError(f"{mpath} is not a virtual subject manifest")
    scans = {s["layer"]: s for s in manifest["scans"]}
    if layer not in scans:
        raise ValueError(f"subject has scans {sorted(scans)}; no scan {layer}")
    s = scans[layer]
    paths = [s["files"]["body"]] + s["files"]["layers"]
    meshes = [trimesh.load(subject_dir / p, process=False) for p in paths]
    labels = np.load(subject_dir / f"scan_{layer}" / "labels.npy")
    return SubjectScan(layer=layer, meshes=meshes, names=["body"] + s["garments"], labels=labels)
