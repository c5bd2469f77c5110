"""Convert anny's MakeHuman right hand (CC0) into cgen-tool's built-in hand asset.

Run once, where the `anny` package is installed:

    python scripts/build_hand_asset.py --out model/hand_anny.npz

The runtime never imports anny: everything the hand needs (template, faces, UVs,
skinning weights folded onto MANO's 16 joints, phenotype blend shapes, anatomical
joint frames, part labels) is written into one compressed npz.
"""

from __future__ import annotations

import argparse
import datetime
import warnings
from collections import Counter
from pathlib import Path

import numpy as np

# anny bone name -> cgen-tool joint (MANO order). Metacarpals and the root fold into the palm.
ANNY_TO_JOINT = {
    "root": 0, "wrist.R": 0,
    "metacarpal1.R": 0, "metacarpal2.R": 0, "metacarpal3.R": 0, "metacarpal4.R": 0,
    "finger2-1.R": 1, "finger2-2.R": 2, "finger2-3.R": 3,     # index
    "finger3-1.R": 4, "finger3-2.R": 5, "finger3-3.R": 6,     # middle
    "finger5-1.R": 7, "finger5-2.R": 8, "finger5-3.R": 9,     # pinky
    "finger4-1.R": 10, "finger4-2.R": 11, "finger4-3.R": 12,  # ring
    "finger1-1.R": 13, "finger1-2.R": 14, "finger1-3.R": 15,  # thumb
}
# The bone of anny whose head is each joint of ours (the palm's is the wrist).
JOINT_BONE = ["wrist.R",
              "finger2-1.R", "finger2-2.R", "finger2-3.R",
              "finger3-1.R", "finger3-2.R", "finger3-3.R",
              "finger5-1.R", "finger5-2.R", "finger5-3.R",
              "finger4-1.R", "finger4-2.R", "finger4-3.R",
              "finger1-1.R", "finger1-2.R", "finger1-3.R"]
# The bone each finger joint's parent segment is measured from (for the straight-finger angle).
PARENT_BONE = {1: "metacarpal1.R", 4: "metacarpal2.R", 7: "metacarpal4.R", 10: "metacarpal3.R"}
PHENOTYPES = ["gender", "age", "muscle", "weight", "height", "proportions"]

LICENCE = (
    "Derived from the MakeHuman hand model shipped in the anny package (NAVER LABS). "
    "MakeHuman assets are CC0 1.0 (public domain dedication); anny's code is Apache-2.0 "
    "and none of it is included here. Converted by scripts/build_hand_asset.py."
)


def _canonical_frame(heads: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and origin of the canonical hand frame, in anny's coordinates.

    Wrist at the origin, +x from the wrist to the middle finger's knuckle, +y out of the
    back of the hand (the palm faces -y), z = x × y.
    """
    wrist = heads["wrist.R"]
    x = heads["finger3-1.R"] - wrist
    x /= np.linalg.norm(x)
    palmar = np.cross(heads["finger2-1.R"] - wrist, heads["finger5-1.R"] - wrist)
    y = -palmar + (palmar @ x) * x
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    return np.stack([x, y, z]), wrist


def _wrist_loop(faces: np.ndarray) -> list[int]:
    """The one boundary loop of the open hand mesh, ordered along the face winding."""
    directed = {(int(a), int(b)) for f in faces for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}
    boundary = {a: b for a, b in directed if (b, a) not in directed}
    start = next(iter(boundary))
    loop, v = [start], boundary[start]
    while v != start:
        loop.append(v)
        v = boundary[v]
    if len(loop) != len(boundary):
        raise RuntimeError(f"expected one boundary loop, found pieces of {len(boundary)} edges")
    return loop


def _connected_labels(labels: np.ndarray, faces: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Reassign stray islands so each part label forms one connected region."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    n = len(labels)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    labels = labels.copy()
    for _ in range(20):
        changed = False
        same = labels[edges[:, 0]] == labels[edges[:, 1]]
        e = edges[same]
        graph = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
        _, comp = connected_components(graph, directed=False)
        for part in np.unique(labels):
            comps = Counter(comp[labels == part].tolist())
            keep = comps.most_common(1)[0][0]
            for c in comps:
                if c == keep:
                    continue
                for v in np.flatnonzero(comp == c):
                    nbrs = np.concatenate([edges[edges[:, 0] == v, 1], edges[edges[:, 1] == v, 0]])
                    others = [lab for lab in labels[nbrs] if lab != part]
                    if others:
                        w = {lab: weights[v, lab] for lab in set(others)}
                        labels[v] = max(w, key=lambda k: (w[k], others.count(k)))
                        changed = True
        if not changed:
            return labels
    raise RuntimeError("part labels did not settle into connected regions")


def build(out: Path) -> None:
    import anny
    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = anny.create_hand_model("R", triangulate_faces=True)
    model = model.double()
    bones = list(model.bone_labels)
    index = {name: i for i, name in enumerate(bones)}
    rest = model.get_rest_model(model._get_phenotype_blendshape_coefficients(
        torch.full((1, len(model.phenotype_labels)), 0.5, dtype=torch.float64),
        torch.zeros(1, 0, dtype=torch.float64), torch.zeros(1, 0, dtype=torch.float64)))
    assert list(model.phenotype_labels) == PHENOTYPES, model.phenotype_labels

    heads_all = rest["rest_bone_heads"][0].numpy()
    orient_all = rest["rest_bone_poses"][0, :, :3, :3].numpy()
    heads = {name: heads_all[i] for i, name in enumerate(bones)}
    rot, origin = _canonical_frame(heads)

    def to_canon(p: np.ndarray) -> np.ndarray:
        return (p - origin) @ rot.T

    # Template at the default phenotype (all 0.5): the blend shapes below are offsets from it.
    blend = model.blendshapes.numpy()                      # [K, V, 3] offsets in anny's frame
    head_blend = model.bone_heads_blendshapes.numpy()      # [K, 21, 3]
    rest_vertices = rest["rest_vertices"][0].numpy()
    faces = model.faces.numpy().astype(np.int64)

    # Cap the wrist: one new vertex at the loop's centroid, a fan of faces wound against the loop.
    loop = _wrist_loop(faces)
    cap = len(rest_vertices)
    cap_faces = np.array([[loop[(i + 1) % len(loop)], loop[i], cap] for i in range(len(loop))])
    faces_closed = np.concatenate([faces, cap_faces])

    def with_cap(points: np.ndarray) -> np.ndarray:  # [..., V, 3] -> [..., V+1, 3]
        centre = points[..., loop, :].mean(axis=-2, keepdims=True)
        return np.concatenate([points, centre], axis=-2)

    vertices = to_canon(with_cap(rest_vertices))
    blend_c = with_cap(blend) @ rot.T                       # offsets rotate, no translation
    joint_heads = np.stack([heads[b] for b in JOINT_BONE])
    joints = to_canon(joint_heads)
    head_blend_c = head_blend[:, [index[b] for b in JOINT_BONE]] @ rot.T

    # Skinning weights folded onto our 16 joints; the cap follows the palm.
    w_idx = model.vertex_bone_indices.numpy()
    w_val = model.vertex_bone_weights.numpy()
    weights = np.zeros((cap + 1, 16))
    fold = np.array([ANNY_TO_JOINT[b] for b in bones])
    for k in range(w_idx.shape[1]):
        np.add.at(weights, (np.arange(cap), fold[w_idx[:, k]]), w_val[:, k])
    weights[cap, 0] = 1.0
    weights /= weights.sum(1, keepdims=True)

    labels = _connected_labels(weights.argmax(1), faces_closed, weights)

    # Fingertip keypoints (MANO order: thumb, index, middle, ring, pinky): the vertex of the
    # distal part furthest along its bone.
    tips = []
    for distal, parent in [(15, 14), (3, 2), (6, 5), (12, 11), (9, 8)]:
        direction = joints[distal] - joints[parent]
        cand = np.flatnonzero(labels == distal)
        tips.append(int(cand[np.argmax((vertices[cand] - joints[distal]) @ direction)]))

    # Anatomical frames (columns: flexion axis X, bone axis Y, palmar axis Z) from the rig's
    # rest bone orientations, which MakeHuman's riggers aligned so that +X curls a finger.
    frames = np.stack([rot @ orient_all[index[b]] for b in JOINT_BONE])
    # Flexion of each finger joint in the rest pose, relative to a straight finger.
    rest_flexion = np.zeros(16)
    for j in range(1, 16):
        if j == 13:
            continue  # the thumb's base has no straight reference: its limits are about rest
        if j in PARENT_BONE:
            mc = index[PARENT_BONE[j]]
            parent_dir = heads_all[index[JOINT_BONE[j]]] - heads_all[mc]
            parent_dir = parent_dir @ rot.T
        else:
            parent_dir = joints[j] - joints[j - 1]
        local = frames[j].T @ (parent_dir / np.linalg.norm(parent_dir))
        rest_flexion[j] = np.arctan2(-local[2], local[1])

    # UVs are per face corner; the cap's corners reuse the loop vertices' UVs and their mean.
    uv = model.texture_coordinates.numpy()
    face_uv = model.face_texture_coordinate_indices.numpy().astype(np.int64)
    used = np.unique(face_uv)
    remap = -np.ones(len(uv), dtype=np.int64)
    remap[used] = np.arange(len(used))
    uv, face_uv = uv[used], remap[face_uv]
    corner_uv = {}
    for f, fu in zip(faces, face_uv):
        for v, u in zip(f, fu):
            corner_uv.setdefault(int(v), int(u))
    cap_uv_index = len(uv)
    uv = np.concatenate([uv, uv[[corner_uv[v] for v in loop]].mean(0, keepdims=True)])
    cap_face_uv = np.array([[corner_uv[a], corner_uv[b], cap_uv_index] for a, b, _ in cap_faces])
    face_uv = np.concatenate([face_uv, cap_face_uv])

    # Phenotype -> blend shape coefficients, as anny computes them: each blend-shape term is a
    # product of piecewise-linear weights of one variation per phenotype; the phenotypes we do
    # not expose (race, cup size, firmness) stay at their defaults and fold into a constant.
    from anny.models.model_data import PHENOTYPE_VARIATIONS
    from anny.models.phenotype import make_phenotype_anchors, phenotype_blendshape_weights

    anchors = make_phenotype_anchors(torch.float64)
    mask = model.stacked_phenotype_blend_shapes_mask.numpy()           # [T, 26]
    columns = [(group, i) for group, names in PHENOTYPE_VARIATIONS.items() for i in range(len(names))]
    term_variation = -np.ones((mask.shape[0], len(PHENOTYPES)), dtype=np.int64)
    fixed_cols = np.array([g not in PHENOTYPES for g, _ in columns])
    default_pheno = torch.full((1, len(PHENOTYPES)), 0.5, dtype=torch.float64)
    # Weights of every variation column at the default phenotype, to fold the fixed ones.
    unit_mask = torch.eye(len(columns), dtype=torch.float64)
    column_default = phenotype_blendshape_weights(default_pheno, PHENOTYPES, anchors, unit_mask, False)[0].numpy()
    term_constant = np.prod(np.where(mask[:, fixed_cols] > 0, column_default[fixed_cols], 1.0), axis=1)
    for p, name in enumerate(PHENOTYPES):
        cols = [c for c, (g, _) in enumerate(columns) if g == name]
        sub = mask[:, cols]
        assert sub.sum(1).max() <= 1
        hit = sub.sum(1) > 0
        term_variation[hit, p] = sub[hit].argmax(1)
    projection = model.phenotype_blendshape_projection
    projection = np.eye(mask.shape[0]) if projection is None else projection.numpy()
    anchor_list = [anchors[name].numpy() for name in PHENOTYPES]
    anchor_array = np.full((len(PHENOTYPES), max(map(len, anchor_list))), np.nan)
    for p, a in enumerate(anchor_list):
        anchor_array[p, : len(a)] = a
    # Our blend shapes are offsets from the default phenotype's rest shape.
    default_coeff = model._get_phenotype_blendshape_coefficients(
        default_pheno, torch.zeros(1, 0, dtype=torch.float64), torch.zeros(1, 0, dtype=torch.float64))[0].numpy()
    from importlib.metadata import version

    np.savez_compressed(
        out,
        vertices=vertices.astype(np.float32),
        faces=faces_closed.astype(np.int32),
        open_face_count=np.int32(len(faces)),
        uv=uv.astype(np.float32),
        face_uv=face_uv.astype(np.int32),
        weights=weights.astype(np.float32),
        part_labels=labels.astype(np.int8),
        joints=joints.astype(np.float32),
        parents=np.array([-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14], dtype=np.int8),
        tip_vertices=np.array(tips, dtype=np.int32),
        joint_frames=frames.astype(np.float32),
        rest_flexion=rest_flexion.astype(np.float32),
        shape_names=np.array(PHENOTYPES),
        shape_default=np.full(len(PHENOTYPES), 0.5, dtype=np.float32),
        shape_anchors=anchor_array.astype(np.float64),
        shape_term_variation=term_variation.astype(np.int8),
        shape_term_constant=term_constant.astype(np.float64),
        shape_projection=projection.astype(np.float32),
        shape_default_coeff=default_coeff.astype(np.float64),
        vertex_blendshapes=blend_c.astype(np.float32),
        joint_blendshapes=head_blend_c.astype(np.float32),
        anny_frame_rotation=rot.astype(np.float64),
        anny_frame_origin=origin.astype(np.float64),
        anny_bones=np.array(bones),
        anny_bone_joint=fold.astype(np.int8),
        provenance=np.array(
            f"anny {version('anny')}, create_hand_model('R', triangulate_faces=True), "
            f"default phenotypes 0.5, built {datetime.date.today().isoformat()}"),
        licence=np.array(LICENCE),
    )
    print(f"wrote {out}: {len(vertices)} vertices, {len(faces_closed)} faces, "
          f"{len(np.unique(labels))} parts, tips {tips}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("model/hand_anny.npz"))
    args = parser.parse_args()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    build(args.out)


if __name__ == "__main__":
    main()
