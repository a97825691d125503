"""sim_link.target: the CubeSat mesh is closed, outward-wound, SwissCube-sized and written as BOP files."""

import json

import numpy as np

from flightpose.bop.ply import load_ply
from flightpose.bop.reader import load_models_info
from flightpose.core.geometry import bbox_corners
from sim_link.target import BODY_SIZE_MM, build_swisscube, write_models


def _signed_volume(v, f):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0


def test_mesh_is_closed_and_outward():
    m = build_swisscube()
    # Every part is closed: each directed edge has its reverse (after merging coincident vertices).
    key = np.unique(np.round(m.vertices, 6), axis=0, return_inverse=True)[1].ravel()
    f = key[m.faces]
    edges = {(int(a), int(b)) for tri in f for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0]))}
    assert all((b, a) in edges for a, b in edges)
    # Outward winding: positive volume, at least the body's.
    assert _signed_volume(m.vertices, m.faces) > np.prod(BODY_SIZE_MM) * 0.99


def test_diameter_is_swisscube_body_diagonal():
    assert abs(build_swisscube().diameter - 178.46) < 0.1


def test_written_models_are_readable(tmp_path):
    write_models(tmp_path)
    mesh = load_ply(tmp_path / "models" / "obj_000001.ply")
    m = build_swisscube()
    info = load_models_info(tmp_path / "models" / "models_info.json")[1]
    assert abs(info.diameter - m.diameter) < 1e-3
    np.testing.assert_allclose(info.min_xyz, mesh.vertices.min(0), atol=1e-3)
    np.testing.assert_allclose(info.size_xyz, np.ptp(mesh.vertices, axis=0), atol=1e-3)
    corners = np.array(json.loads((tmp_path / "swisscube_bbox.json").read_text()))
    np.testing.assert_allclose(corners, bbox_corners(mesh.vertices), atol=1e-3)
    # The written mesh has the same extent as the rendered one, with more vertices (for ADD).
    np.testing.assert_allclose(bbox_corners(m.vertices), corners, atol=1e-3)
    assert len(mesh.vertices) > len(m.vertices) and mesh.colors is not None


def test_target_is_not_symmetric():
    """Faces differ: no two panels share a material map, so no face permutation looks the same."""
    maps = [p.material_map for p in build_swisscube().panels]
    for i in range(len(maps)):
        for j in range(i + 1, len(maps)):
            if maps[i].shape == maps[j].shape:
                assert not np.array_equal(maps[i], maps[j])
                assert not np.array_equal(maps[i], maps[j][::-1, ::-1])
