"""The statistical body model: PCA against held-out anny bodies, MVC joints, skinning."""

import numpy as np
import pytest
import trimesh

from pipeline.body.model import BodyModel, load_heldout
from pipeline.geometry import rodrigues
from pipeline.body.mvc import mean_value_coordinates

# Stated error bounds (measured with `station bench body-model`: PCA 13.2 mm, MVC mean 6.2 mm /
# max 82.7 mm on these twelve bodies, which were chosen to be hard: wide local changes and
# extreme builds outside the PCA sample).
PCA_HELDOUT_MEAN_MM = 15.0
MVC_HELDOUT_MEAN_MM = 7.0
MVC_HELDOUT_MAX_MM = 90.0


@pytest.fixture(scope="module")
def model():
    return BodyModel.load()


@pytest.fixture(scope="module")
def heldout():
    return load_heldout()


def test_model_is_complete_and_consistent(model):
    """The committed model has the topology, rig and labels the later stages rely on."""
    assert model.template.shape == (13718, 3)
    assert model.shape_dirs.shape == (15, 13718, 3)
    assert model.faces.shape == (27420, 3)
    assert trimesh.Trimesh(model.template, model.faces, process=False).is_watertight
    assert model.provenance["anny_version"] == "0.6.2"
    assert model.provenance["variance_explained"] > 0.99
    # game-engine bone names, a tree rooted at Root, parents listed before children
    for name in ["pelvis", "spine_01", "upperarm_l", "lowerarm_r", "thigh_l", "calf_r", "foot_l", "head"]:
        model.joint_index(name)
    assert model.parents[0] == -1 and all(model.parents[j] < j for j in range(1, model.n_joints))
    np.testing.assert_allclose(model.skin_weights.sum(1), 1.0, atol=1e-5)
    # rest bone frames are rotations
    R = model.rest_rotations
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    # every required part exists, on both sides
    for part in [
        "head",
        "neck",
        "torso_upper",
        "torso_lower",
        "pelvis",
        "upperarm_l",
        "forearm_r",
        "hand_l",
        "thigh_r",
        "shin_l",
        "foot_r",
    ]:
        assert model.part_mask(part).sum() > 100


def test_axes_and_units(model):
    """+Y up, metres, feet on y = 0, facing +Z, left arm on +X."""
    v = model.template
    assert abs(v[:, 1].min()) < 0.01 and 1.5 < v[:, 1].max() < 2.0
    toes = v[model.part_mask("foot_l", "foot_r")]
    heels_to_toes = toes[:, 2].max() - model.joints()[model.joint_index("foot_l"), 2]
    assert heels_to_toes > 0.08  # toes point to +Z
    assert v[model.part_mask("hand_l"), 0].mean() > 0.3
    assert v[model.part_mask("head"), 1].min() > 1.4


def test_pca_reproduces_heldout_bodies(model, heldout):
    """Held-out anny bodies (not in the PCA sample) projected onto the 15 components and rebuilt."""
    verts = heldout["vertices"].astype(np.float64)
    rec = model.shape(model.project(verts))
    err = np.linalg.norm(rec - verts, axis=2).mean() * 1000
    assert err < PCA_HELDOUT_MEAN_MM
    # and the mean body alone is far worse: the components do real work
    base = np.linalg.norm(model.template - verts, axis=2).mean() * 1000
    assert base > 2.5 * err


def test_mvc_joints_follow_heldout_bodies(model, heldout):
    """Eq. 1 joints (MVC from the template) on held-out bodies vs anny's own joints."""
    J = np.einsum("jv,nvc->njc", model.mvc, heldout["vertices"].astype(np.float64))
    err = np.linalg.norm(J - heldout["joints"], axis=2) * 1000
    assert err.mean() < MVC_HELDOUT_MEAN_MM
    assert err.max() < MVC_HELDOUT_MAX_MM
    # the model's joints(betas) are exactly Lambda T(beta)
    b = np.random.default_rng(3).normal(size=model.n_shape)
    np.testing.assert_allclose(model.joints(b), model.mvc @ model.shape(b), atol=1e-6)


def test_mvc_linear_precision_on_a_closed_mesh():
    """MVC reproduce points inside and outside a sphere, and follow an affine deformation."""
    m = trimesh.creation.icosphere(3)
    pts = np.array([[0.1, 0.2, -0.3], [0.0, 0.0, 0.0], [0.5, -0.4, 0.1], [1.5, 0.2, 0.0]])
    w = mean_value_coordinates(m.vertices, m.faces, pts)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-9)
    np.testing.assert_allclose(w @ m.vertices, pts, atol=1e-9)
    A = np.array([[2.0, 0.3, 0.0], [0.0, 1.0, 0.1], [0.0, 0.0, 0.5]])
    np.testing.assert_allclose(w @ (m.vertices @ A.T + [1, 2, 3]), pts @ A.T + [1, 2, 3], atol=1e-9)
    with pytest.raises(ValueError, match="faces"):
        mean_value_coordinates(m.vertices, m.faces[:, :2], pts)


def test_rest_pose_reproduces_shape(model):
    b = np.random.default_rng(0).normal(size=model.n_shape)
    v, j = model.posed(b)
    np.testing.assert_allclose(v, model.shape(b), atol=1e-6)
    np.testing.assert_allclose(j, model.joints(b), atol=1e-6)


def _descendants(model, root):
    out = {root}
    for j in range(model.n_joints):
        if model.parents[j] in out:
            out.add(j)
    return out


@pytest.mark.parametrize("joint", ["lowerarm_l", "calf_r", "head"])
def test_skinning_one_joint_moves_exactly_its_vertices(model, joint):
    """Rotate one joint by a known rotation; vertices weighted only to it and its children move
    rigidly about its centre, vertices with no weight on them stay put."""
    b = np.random.default_rng(1).normal(size=model.n_shape)
    j = model.joint_index(joint)
    chain = np.array(sorted(_descendants(model, j)))
    on_chain = np.isin(model.skin_indices, chain) & (model.skin_weights > 0)
    w_chain = (model.skin_weights * on_chain).sum(1)
    pose = np.zeros((model.n_joints, 3))
    aa = np.array([0.3, -0.5, 0.8])
    pose[j] = aa
    rest = model.shape(b)
    v, _ = model.posed(b, pose)
    J = model.joints(b)[j]
    R_world = model.rest_rotations[j] @ rodrigues(aa) @ model.rest_rotations[j].T

    still = w_chain < 1e-9
    np.testing.assert_allclose(v[still], rest[still], atol=1e-6)  # float32 model data
    rigid = w_chain > 1 - 1e-6
    assert rigid.sum() > 50
    np.testing.assert_allclose(v[rigid], (rest[rigid] - J) @ R_world.T + J, atol=1e-6)
    moved = np.linalg.norm(v - rest, axis=1) > 1e-6
    assert np.array_equal(moved[w_chain > 1e-3], np.ones((w_chain > 1e-3).sum(), dtype=bool))


def test_global_transform_and_batching(model):
    """A batch of poses gives the same vertices as one at a time; the global transform applies last."""
    rng = np.random.default_rng(2)
    b = rng.normal(size=model.n_shape)
    poses = rng.normal(0, 0.2, (3, model.n_joints, 3))
    T = np.eye(4)
    T[:3, :3] = rodrigues(np.array([0.0, 1.2, 0.0]))
    T[:3, 3] = [0.1, 0.0, -0.2]
    batch, _ = model.posed(b, poses, T)
    for i in range(3):
        one, _ = model.posed(b, poses[i])
        np.testing.assert_allclose(batch[i], one @ T[:3, :3].T + T[:3, 3], atol=1e-9)


def test_bad_arguments_are_refused(model):
    with pytest.raises(ValueError, match="15 coefficients"):
        model.shape(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        model.shape(np.full(15, np.nan))
    with pytest.raises(ValueError, match="axis-angle"):
        model.joint_transforms(np.zeros((5, 3)), model.joints())
    with pytest.raises(KeyError, match="no joint"):
        model.joint_index("LeftUpLeg")
    with pytest.raises(FileNotFoundError, match="rebuild"):
        BodyModel.load("/nonexistent/body_model.npz")
