"""Build the statistical body model from anny (run once; its output is committed).

This is the only module that imports torch and anny; both come from the optional
``build-model`` extra (``pip install -e .[build-model]``, with ``torch==2.13.0``).
Nothing at run time imports it.

What it does (Hu et al. 2017, Sec. 5.1):

1. Samples a population of adults from anny's WHO-calibrated ``SimpleShapeDistribution``
   plus random local shape changes, all in anny's rest A-pose and topology.
2. Converts every body from anny's frame (Z up, -Y front) to ours (+Y up, +Z front, metres)
   and stands it on the floor: its ``Root`` joint (anny puts it between the soles) at the origin.
3. PCA with k = 15 (Eq. 2):  T(beta) = T_bar + sum_k beta_k S_k, with S_k = sigma_k e_k so that
   beta ~ N(0, I) over the population.
4. Mean value coordinates (Ju et al. 2005) of each rest joint with respect to the mean mesh
   (Eq. 1):  J_j(beta) = sum_i lambda_ji T_i(beta).  Computed once on the template.
5. Keeps the ``game_engine`` rig: bone names, parents, rest bone orientations, sparse skin weights.
6. Labels each vertex with a body part (head, neck, torso_upper, torso_lower, pelvis, upperarm_l,
   forearm_l, hand_l, thigh_l, shin_l, foot_l and the _r ones) from its dominant bone, with anny's UV
   segmentation deciding head, hands and feet.
7. Exports a dozen held-out bodies that were not in the PCA sample (other seeds, wider local
   changes, and extreme but real builds) for the tests, the fitting and ``station synth --body
   heldout:N``.

Run:  ``python -m pipeline.body.build [--samples 500] [--seed 7]`` (about 2 minutes after anny's
first model build, which itself takes a minute or more and caches ~0.8 GB).
"""

from __future__ import annotations

import argparse
import datetime
import json
import time
from pathlib import Path

import numpy as np

from pipeline.body.mvc import mean_value_coordinates

DATA_DIR = Path(__file__).with_name("data")
N_COMPONENTS = 15
RIG = "game_engine"

# anny (x, y, z) with z up and -y front  ->  ours (x, z, -y): +Y up, +Z front.  det = +1.
ANNY_TO_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

# Dominant game_engine bone -> body part.  Fingers and thumb go to the hand, ball to the foot.
BONE_TO_PART = {
    "Root": "pelvis",
    "pelvis": "pelvis",
    "spine_01": "torso_lower",
    "spine_02": "torso_lower",
    "spine_03": "torso_upper",
    "clavicle_l": "torso_upper",
    "clavicle_r": "torso_upper",
    "upperarm_l": "upperarm_l",
    "upperarm_r": "upperarm_r",
    "lowerarm_l": "forearm_l",
    "lowerarm_r": "forearm_r",
    "hand_l": "hand_l",
    "hand_r": "hand_r",
    "neck_01": "neck",
    "head": "head",
    "thigh_l": "thigh_l",
    "thigh_r": "thigh_r",
    "calf_l": "shin_l",
    "calf_r": "shin_r",
    "foot_l": "foot_l",
    "foot_r": "foot_r",
    "ball_l": "foot_l",
    "ball_r": "foot_r",
}
PART_NAMES = [
    "head", "neck", "torso_upper", "torso_lower", "pelvis",
    "upperarm_l", "forearm_l", "hand_l", "upperarm_r", "forearm_r", "hand_r",
    "thigh_l", "shin_l", "foot_l", "thigh_r", "shin_r", "foot_r",
]  # fmt: skip


def _bone_part(label: str) -> str:
    if label in BONE_TO_PART:
        return BONE_TO_PART[label]
    side = label[-1]  # index_01_l, thumb_03_r, ...
    return f"hand_{side}"


def _make_model():
    import anny

    return anny.Anny(rig=RIG, local_changes="default")


def _forward(model, phenotype: dict, local_changes, batch: int = 50):
    """Rest vertices (N, V, 3), joints (N, J, 3), bone poses (N, J, 4, 4), anny frame, float64."""
    import torch

    n = len(next(iter(phenotype.values())))
    verts, heads, poses = [], [], []
    with torch.no_grad():
        for s in range(0, n, batch):
            sl = slice(s, min(n, s + batch))
            out = model(
                phenotype_kwargs={k: torch.as_tensor(v[sl], dtype=torch.float64) for k, v in phenotype.items()},
                local_changes_kwargs=torch.as_tensor(local_changes[sl], dtype=torch.float64),
            )
            verts.append(out["rest_vertices"].numpy())
            heads.append(out["rest_bone_heads"].numpy())
            poses.append(out["rest_bone_poses"].numpy())
    return np.concatenate(verts), np.concatenate(heads), np.concatenate(poses)


def _to_yup(verts, heads, poses):
    """Convert to +Y up and put each body's Root joint (between the soles) at the origin."""
    root = heads[:, :1, :]
    v = (verts - root) @ ANNY_TO_YUP.T
    h = (heads - root) @ ANNY_TO_YUP.T
    r = np.einsum("ab,njbc->njac", ANNY_TO_YUP, poses[:, :, :3, :3])
    return v, h, r


def _sample_population(model, n: int, rng: np.random.Generator, *, change_prob, change_scale):
    """Adults from anny's WHO-calibrated distribution plus random local shape changes."""
    import torch
    from anny.shape_distribution import SimpleShapeDistribution

    torch.manual_seed(int(rng.integers(2**31)))
    dist = SimpleShapeDistribution(
        model,
        morphological_age_distribution=torch.distributions.Uniform(
            torch.tensor(18.0, dtype=torch.float64), torch.tensor(85.0, dtype=torch.float64)
        ),
    )
    _, pheno = dist.sample(n)
    pheno = {k: v.numpy() for k, v in pheno.items()}
    n_lc = len(model.local_change_labels)
    active = rng.random((n, n_lc)) < change_prob
    lc = np.where(active, rng.uniform(-change_scale, change_scale, (n, n_lc)), 0.0)
    return pheno, lc


def _extreme_builds(model, rng: np.random.Generator):
    """Six real but extreme adult builds (anny phenotype values in [0, 1])."""
    base = {k: 0.5 for k in model.phenotype_labels}
    builds = [
        dict(gender=1.0, age=0.55, height=1.0, weight=0.05, muscle=0.3, proportions=0.6),  # tall, very thin man
        dict(gender=0.0, age=0.6, height=0.0, weight=1.0, muscle=0.3, proportions=0.3),  # short, heavy woman
        dict(gender=1.0, age=0.5, height=0.7, weight=0.7, muscle=1.0, proportions=0.7),  # very muscular man
        dict(gender=0.0, age=0.95, height=0.25, weight=0.6, muscle=0.1, proportions=0.4),  # elderly woman
        dict(gender=1.0, age=0.7, height=0.45, weight=1.0, muscle=0.2, proportions=0.2),  # obese man
        dict(gender=0.0, age=0.5, height=0.9, weight=0.2, muscle=0.6, proportions=1.0),  # tall athletic woman
    ]
    pheno = {k: np.array([{**base, **b}[k] for b in builds], dtype=np.float64) for k in model.phenotype_labels}
    n_lc = len(model.local_change_labels)
    lc = np.where(rng.random((len(builds), n_lc)) < 0.3, rng.uniform(-0.8, 0.8, (len(builds), n_lc)), 0.0)
    return pheno, lc


def _part_labels(model, dominant_bone: np.ndarray) -> np.ndarray:
    """(V,) int8 index into PART_NAMES, from the dominant bone; UV segmentation for head/hands/feet."""
    from anny.face_segmentation import get_face_segmentation_mask

    labels = np.array([PART_NAMES.index(_bone_part(model.bone_labels[b])) for b in dominant_bone], dtype=np.int8)
    faces = model.faces.numpy()
    uv_rules = [("hand.L", "hand_l"), ("hand.R", "hand_r"), ("foot.L", "foot_l"), ("foot.R", "foot_r")]
    for uv_label, part in uv_rules:
        mask = get_face_segmentation_mask(model, [uv_label]).numpy()
        labels[np.unique(faces[mask])] = PART_NAMES.index(part)
    # The UV "head" region reaches down the neck; keep the neck where its bone dominates.
    head_faces = get_face_segmentation_mask(model, ["head"]).numpy()
    head_v = np.unique(faces[head_faces])
    keep_neck = labels[head_v] == PART_NAMES.index("neck")
    labels[head_v[~keep_neck]] = PART_NAMES.index("head")
    return labels


def build(n_samples: int = 500, seed: int = 7, out_dir: Path = DATA_DIR) -> dict:
    import anny

    t0 = time.time()
    rng = np.random.default_rng(seed)
    model = _make_model()
    faces = model.get_triangular_faces().numpy().astype(np.int32)
    print(f"anny {anny.__version__} model ready in {time.time() - t0:.0f} s; sampling {n_samples} adults")

    pheno, lc = _sample_population(model, n_samples, rng, change_prob=0.3, change_scale=0.6)
    verts, heads, rots = _to_yup(*_forward(model, pheno, lc))
    V = verts.shape[1]
    X = verts.reshape(n_samples, -1)

    # Eq. 2: PCA.  X = U s Wt;  S_k = sigma_k e_k with sigma_k = s_k / sqrt(N - 1).
    mean = X.mean(0)
    _, s, wt = np.linalg.svd(X - mean, full_matrices=False)
    var = s**2 / (n_samples - 1)
    explained = float(var[:N_COMPONENTS].sum() / var.sum())
    sigma = np.sqrt(var[:N_COMPONENTS])
    shape_dirs = (wt[:N_COMPONENTS] * sigma[:, None]).reshape(N_COMPONENTS, V, 3)
    template = mean.reshape(V, 3)
    print(f"PCA: {N_COMPONENTS} components explain {explained * 100:.2f}% of the variance")

    # Rest joints and bone orientations of the population mean.
    mean_joints = heads.mean(0)
    # Mean rest orientation per bone, projected back onto SO(3).
    u, _, vt = np.linalg.svd(rots.mean(0))
    rest_rot = u @ vt

    # Eq. 1: mean value coordinates of every rest joint w.r.t. the template mesh.
    t1 = time.time()
    mvc = mean_value_coordinates(template, faces, mean_joints)
    print(f"MVC weights {mvc.shape} in {time.time() - t1:.1f} s")

    # Skin weights and parts.
    bone_idx = model.vertex_bone_indices.numpy().astype(np.int16)
    bone_w = model.vertex_bone_weights.numpy().astype(np.float32)
    bone_w /= bone_w.sum(1, keepdims=True)
    dominant = bone_idx[np.arange(V), bone_w.argmax(1)]
    parts = _part_labels(model, dominant)

    # Held-out bodies: not in the PCA sample.
    wide_pheno, wide_lc = _sample_population(
        model, 6, np.random.default_rng(seed + 1000), change_prob=0.5, change_scale=1.0
    )
    ext_pheno, ext_lc = _extreme_builds(model, np.random.default_rng(seed + 2000))
    ho_pheno = {k: np.concatenate([wide_pheno[k], ext_pheno[k]]) for k in model.phenotype_labels}
    ho_verts, ho_heads, _ = _to_yup(*_forward(model, ho_pheno, np.concatenate([wide_lc, ext_lc])))
    # Plus a larger in-distribution held-out set, only for the figures in the provenance note.
    ind_pheno, ind_lc = _sample_population(
        model, 50, np.random.default_rng(seed + 3000), change_prob=0.3, change_scale=0.6
    )
    ind_verts, ind_heads, _ = _to_yup(*_forward(model, ind_pheno, ind_lc))

    def pca_error_mm(v):
        d = v.reshape(len(v), -1) - mean
        coeff = d @ shape_dirs.reshape(N_COMPONENTS, -1).T / (sigma**2)[None, :]
        rec = mean + coeff @ shape_dirs.reshape(N_COMPONENTS, -1)
        return float(np.linalg.norm((rec - v.reshape(len(v), -1)).reshape(len(v), V, 3), axis=2).mean() * 1000)

    def mvc_error_mm(v, h):
        err = np.linalg.norm(np.einsum("jv,nvc->njc", mvc, v) - h, axis=2) * 1000
        return float(err.mean()), float(err.max())

    stats = {
        "anny_version": anny.__version__,
        "rig": RIG,
        "samples": n_samples,
        "seed": seed,
        "components": N_COMPONENTS,
        "variance_explained": round(explained, 5),
        "vertices": int(V),
        "faces": int(len(faces)),
        "joints": int(len(model.bone_labels)),
        "pca_in_distribution_mean_mm": round(pca_error_mm(ind_verts), 3),
        "pca_heldout_mean_mm": round(pca_error_mm(ho_verts), 3),
        "mvc_in_distribution_mean_mm": round(mvc_error_mm(ind_verts, ind_heads)[0], 3),
        "mvc_in_distribution_max_mm": round(mvc_error_mm(ind_verts, ind_heads)[1], 3),
        "mvc_heldout_mean_mm": round(mvc_error_mm(ho_verts, ho_heads)[0], 3),
        "mvc_heldout_max_mm": round(mvc_error_mm(ho_verts, ho_heads)[1], 3),
        "built": datetime.date.today().isoformat(),
        "build_seconds": round(time.time() - t0, 1),
    }
    print(json.dumps(stats, indent=2))

    out_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        out_dir / "body_model.npz",
        template=template.astype(np.float32),
        shape_dirs=shape_dirs.astype(np.float32),
        shape_sigma=sigma.astype(np.float32),
        faces=faces,
        mvc=mvc.astype(np.float32),
        rest_joints=mean_joints.astype(np.float32),
        rest_rotations=rest_rot.astype(np.float32),
        joint_names=np.array(model.bone_labels),
        parents=np.array(model.bone_parents, dtype=np.int16),
        skin_indices=bone_idx,
        skin_weights=bone_w,
        part_labels=parts,
        part_names=np.array(PART_NAMES),
    )
    np.savez_compressed(
        out_dir / "heldout_bodies.npz",
        vertices=ho_verts.astype(np.float32),
        joints=ho_heads.astype(np.float32),
        kind=np.array(["wide-local-changes"] * 6 + ["extreme-build"] * 6),
        **{f"phenotype_{k}": v.astype(np.float32) for k, v in ho_pheno.items()},
    )
    (out_dir / "provenance.json").write_text(json.dumps(stats, indent=2) + "\n")
    return stats


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=500)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--out", type=Path, default=DATA_DIR)
    a = p.parse_args()
    build(a.samples, a.seed, a.out)


if __name__ == "__main__":
    main()
