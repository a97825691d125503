"""A writer for tiny BOP trees (SwissCube layout), for tests: real files, a box target, known poses.

    from tests.bop_fixture import write_bop_tree
    tree = write_bop_tree(tmp_path, n_scenes=2, frames_per_scene=3)
    tree.frames[i]  -> dict(image_path, mask_path, K, R, t_mm, obj_id, scene_id, image_id, split)

Images are rendered as the filled silhouette of the box (lit face colours over a dark background),
masks as its silhouette, so a detector has something to see. Pure numpy + OpenCV.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from flightpose.core.intrinsics import intrinsics_from_fov

BOX_SIZE_MM = (100.0, 100.0, 100.0)


def box_mesh(size_mm=BOX_SIZE_MM, subdivisions: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A box centred at the origin: vertices (N, 3) mm and triangles (M, 3). `subdivisions` adds
    vertices on the surface (a grid per face) so that ADD/ADI have more than the 8 corners."""
    sx, sy, sz = (s / 2.0 for s in size_mm)
    n = subdivisions + 2
    g = np.linspace(-1.0, 1.0, n)
    verts, faces = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            a, b = [i for i in range(3) if i != axis]
            uu, vv = np.meshgrid(g, g, indexing="ij")
            p = np.zeros((n * n, 3))
            p[:, axis] = sign
            p[:, a] = uu.ravel()
            p[:, b] = vv.ravel()
            base = sum(len(v) for v in verts)
            verts.append(p)
            for i in range(n - 1):
                for j in range(n - 1):
                    q = base + i * n + j
                    faces.append((q, q + n, q + n + 1))
                    faces.append((q, q + n + 1, q + 1))
    v = np.concatenate(verts) * np.array([sx, sy, sz])
    return v, np.asarray(faces, np.int64)


def write_ply(path, vertices, faces=None, colors=None, binary: bool = False) -> Path:
    """Write a PLY mesh (ASCII or binary little-endian); float32 vertices, uchar colours, int faces."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    vertices = np.asarray(vertices, np.float32)
    header = [
        "ply",
        f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
        "comment flightpose test",
        f"element vertex {len(vertices)}",
        "property float x",
        "property float y",
        "property float z",
    ]
    if colors is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    if faces is not None:
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    head = ("\n".join(header) + "\n").encode("ascii")
    if binary:
        vfields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
        if colors is not None:
            vfields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        v = np.zeros(len(vertices), vfields)
        v["x"], v["y"], v["z"] = vertices.T
        if colors is not None:
            v["red"], v["green"], v["blue"] = np.asarray(colors, np.uint8).T
        body = v.tobytes()
        if faces is not None:
            f = np.zeros(len(faces), [("n", "u1"), ("v", "<i4", (3,))])
            f["n"] = 3
            f["v"] = faces
            body += f.tobytes()
        path.write_bytes(head + body)
    else:
        lines = []
        for i, p in enumerate(vertices):
            row = " ".join(repr(float(c)) for c in p)
            if colors is not None:
                row += " " + " ".join(str(int(c)) for c in colors[i])
            lines.append(row)
        for f in faces if faces is not None else []:
            lines.append(f"{len(f)} " + " ".join(str(int(i)) for i in f))
        path.write_bytes(head + ("\n".join(lines) + "\n").encode("ascii"))
    return path


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


_FACE_COLOURS = np.array(
    [[200, 80, 60], [60, 200, 80], [80, 60, 200], [200, 200, 60], [60, 200, 200], [200, 60, 200]], np.uint8
)


def render_box(vertices, faces, R, t, K, size_wh) -> tuple[np.ndarray, np.ndarray]:
    """A flat-shaded BGR image of the box and its visible mask (uint8 0/255), painter's algorithm."""
    w, h = size_wh
    image = np.full((h, w, 3), 12, np.uint8)
    mask = np.zeros((h, w), np.uint8)
    X = vertices @ R.T + t
    uvw = X @ K.T
    uv = uvw[:, :2] / uvw[:, 2:3]
    depth = X[faces].mean(axis=1)[:, 2]
    per_face = max(1, len(faces) // 6)
    for f in np.argsort(-depth):
        poly = np.round(uv[faces[f]] * 16).astype(np.int32)  # 4 fractional bits
        colour = tuple(int(c) for c in _FACE_COLOURS[min(5, f // per_face)])
        cv2.fillConvexPoly(image, poly, colour, lineType=cv2.LINE_AA, shift=4)
        cv2.fillConvexPoly(mask, poly, 255, shift=4)
    return image, mask


@dataclass
class BopTree:
    root: Path
    vertices: np.ndarray
    faces: np.ndarray
    diameter: float
    frames: list[dict] = field(default_factory=list)

    def split_frames(self, split: str) -> list[dict]:
        return [f for f in self.frames if f["split"] == split]


def write_bop_tree(
    root,
    n_scenes: int = 2,
    frames_per_scene: int = 3,
    size_wh=(128, 128),
    diagonal_fov_deg: float = 100.0,
    depth_range_d=(1.5, 10.0),
    obj_id: int = 1,
    padded_keys: bool = False,
    binary_ply: bool = True,
    splits=("testing",),
    subdivisions: int = 2,
    seed: int = 0,
    jpeg_quality: int = 95,
) -> BopTree:
    """Write a tiny BOP tree under `root`: one box object, `n_scenes` sequences seq_XXXXXX/000000.

    Frames get random rotations and depths spread evenly over `depth_range_d` (in diameters), the
    object near the image centre. Scene i goes to splits[i % len(splits)]. `padded_keys` writes
    scene JSON keys as "000012" instead of "12".
    """
    root = Path(root)
    rng = np.random.default_rng(seed)
    vertices, faces = box_mesh(subdivisions=subdivisions)
    corners = np.array([[x, y, z] for x in (-50.0, 50.0) for y in (-50.0, 50.0) for z in (-50.0, 50.0)])
    diameter = float(np.linalg.norm(np.array(BOX_SIZE_MM)))
    colors = np.tile(np.array([[180, 180, 180]], np.uint8), (len(vertices), 1))
    write_ply(root / "models" / f"obj_{obj_id:06d}.ply", vertices, faces, colors, binary=binary_ply)
    mn = vertices.min(axis=0)
    info = {
        str(obj_id): {
            "diameter": diameter,
            "min_x": mn[0],
            "min_y": mn[1],
            "min_z": mn[2],
            "size_x": BOX_SIZE_MM[0],
            "size_y": BOX_SIZE_MM[1],
            "size_z": BOX_SIZE_MM[2],
        }
    }
    (root / "models" / "models_info.json").write_text(json.dumps(info, indent=2))
    (root / "swisscube_bbox.json").write_text(json.dumps([corners.tolist()]))

    w, h = size_wh
    K = intrinsics_from_fov(w, h, diagonal_fov_deg)
    n_total = n_scenes * frames_per_scene
    depths = np.linspace(depth_range_d[0], depth_range_d[1], n_total) * diameter
    tree = BopTree(root, vertices, faces, diameter)
    lists: dict[str, list[str]] = {s: [] for s in splits}
    for s in range(n_scenes):
        scene_rel = f"seq_{s:06d}/000000"
        scene = root / scene_rel
        (scene / "rgb").mkdir(parents=True, exist_ok=True)
        (scene / "mask_visib").mkdir(parents=True, exist_ok=True)
        split = splits[s % len(splits)]
        gt, cam, gt_info = {}, {}, {}
        for i in range(frames_per_scene):
            z = depths[s * frames_per_scene + i]
            R = _rotation(rng)
            t = np.array([rng.uniform(-0.1, 0.1) * z, rng.uniform(-0.1, 0.1) * z, z])
            image, mask = render_box(vertices, faces, R, t, K, size_wh)
            key = f"{i:06d}" if padded_keys else str(i)
            image_path = scene / "rgb" / f"{i:06d}.jpg"
            mask_path = scene / "mask_visib" / f"{i:06d}_000000.png"
            cv2.imwrite(str(image_path), image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            cv2.imwrite(str(mask_path), mask)
            gt[key] = [{"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist(), "obj_id": obj_id}]
            cam[key] = {"cam_K": K.ravel().tolist(), "depth_scale": 1.0}
            ys, xs = np.nonzero(mask)
            bbox = (
                [int(xs.min()), int(ys.min()), int(np.ptp(xs) + 1), int(np.ptp(ys) + 1)]
                if len(xs)
                else [-1] * 4
            )
            n_vis = int((mask > 0).sum())
            gt_info[key] = [
                {
                    "bbox_obj": bbox,
                    "bbox_visib": bbox,
                    "px_count_all": n_vis,
                    "px_count_valid": n_vis,
                    "px_count_visib": n_vis,
                    "visib_fract": 1.0,
                }
            ]
            lists[split].append(f"{scene_rel}/rgb/{i:06d}.jpg")
            tree.frames.append(
                dict(
                    image_path=image_path,
                    mask_path=mask_path,
                    K=K,
                    R=R,
                    t_mm=t,
                    obj_id=obj_id,
                    scene_id=scene_rel,
                    image_id=i,
                    split=split,
                    mask=mask > 0,
                )
            )
        (scene / "scene_gt.json").write_text(json.dumps(gt, indent=1))
        (scene / "scene_camera.json").write_text(json.dumps(cam, indent=1))
        (scene / "scene_gt_info.json").write_text(json.dumps(gt_info, indent=1))
    for split, lines in lists.items():
        (root / f"{split}.txt").write_text("\n".join(lines) + "\n")
    return tree


def tiny_tree_and_model(root, silent_levels=()) -> tuple:
    """Two scenes of three frames and a constant model predicting frame 0's pose, its internal camera
    at a different focal length and size than the sensor (so the warp is exercised)."""
    root = Path(root)
    tree = write_bop_tree(root, n_scenes=2, frames_per_scene=3)
    f0 = tree.frames[0]
    K_int = np.array([[0.8 * f0["K"][0, 0], 0, 48.0], [0, 0.8 * f0["K"][1, 1], 48.0], [0, 0, 1]])
    model = write_constant_model(
        root / "constant.onnx",
        f0["R"],
        f0["t_mm"],
        K_int,
        size_wh=(96, 96),
        strides=(8, 16, 32),
        silent_levels=silent_levels,
    )
    return tree, model


def write_constant_model(
    path,
    R,
    t,
    K_int,
    size_wh=(128, 128),
    strides=(8, 16, 32),
    silent_levels=(),
    keypoints=None,
    diameter: float | None = None,
    fovea_fill: float | None = None,
) -> Path:
    """A real ONNX artifact (flightpose metadata) whose network ignores the image and predicts one
    fixed pose: every cell's corners are the projection of `keypoints` under (R, t) in K_int; the
    cell nearest the projected centre scores 0.9, all others 0.01; levels in `silent_levels` (indices)
    score 0.01 everywhere (no detection). An oracle for exactly the frames that have that pose."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from flightpose.estimate.artifact import FORMAT_VERSION, ArtifactMetadata

    w, h = size_wh
    K_int = np.asarray(K_int, np.float64)
    if keypoints is None:
        keypoints = np.array([[x, y, z] for x in (-50.0, 50.0) for y in (-50.0, 50.0) for z in (-50.0, 50.0)])
    keypoints = np.asarray(keypoints, np.float64)
    X = keypoints @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
    uv = (X @ K_int.T)[:, :2] / (X @ K_int.T)[:, 2:3]
    centre = uv.mean(axis=0)
    levels = [f"P{3 + k}" for k in range(len(strides))]
    nodes, outputs = [], []
    image_in = helper.make_tensor_value_info("image", TensorProto.UINT8, [1, h, w, 3])
    for k, (name, s) in enumerate(zip(levels, strides, strict=True)):
        rows, cols = (h + s - 1) // s, (w + s - 1) // s
        scores = np.full((1, rows * cols, 1), 0.01, np.float32)
        if k not in silent_levels:
            i = int(np.clip(centre[1] // s, 0, rows - 1))
            j = int(np.clip(centre[0] // s, 0, cols - 1))
            scores[0, i * cols + j, 0] = 0.9
        corners = np.broadcast_to(uv.astype(np.float32), (1, rows * cols, 1, 8, 2)).copy()
        for out_name, value in ((f"scores_{name}", scores), (f"corners_{name}", corners)):
            nodes.append(helper.make_node("Constant", [], [out_name], value=numpy_helper.from_array(value)))
            outputs.append(helper.make_tensor_value_info(out_name, TensorProto.FLOAT, list(value.shape)))
    graph = helper.make_graph(nodes, "constant_pose", [image_in], outputs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    md = ArtifactMetadata(
        format_version=FORMAT_VERSION,
        object_name="box",
        class_names=["box"],
        keypoints_mm=keypoints.tolist(),
        diameter_mm=diameter or float(np.linalg.norm(np.ptp(keypoints, axis=0))),
        internal_K=K_int.tolist(),
        input_size=(w, h),
        levels=levels,
        strides=list(strides),
        reference_sizes=[4.0 * s for s in strides],
        fusion={"objectness_threshold": 0.3, "alpha": 10.0, "lam": 1.0},
        normalization={},
        backbone="constant",
        train_config={},
        dataset={},
        eval_summary={},
        fovea=None if fovea_fill is None else {"fill": fovea_fill},
    )
    for key, value in md.to_props().items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=key, value=value))
    onnx.checker.check_model(model)
    path = Path(path)
    onnx.save(model, str(path))
    return path


def write_two_pass_model(path) -> Path:
    """A constant artifact trained for the fovea pass (fill 0.6): 128² internal camera of the SwissCube
    sensor, the target 900 mm straight ahead. The wide pass always finds it, so every frame runs both."""
    from flightpose.core.intrinsics import SWISSCUBE_K_INT, scale_intrinsics

    K_int = scale_intrinsics(np.asarray(SWISSCUBE_K_INT), 0.25)
    return write_constant_model(
        path, np.eye(3), np.array([0.0, 0.0, 900.0]), K_int, size_wh=(128, 128), fovea_fill=0.6
    )
