"""Model-based refinement (flightpose.refine.refiner) on frames the simulator renders."""

from __future__ import annotations

import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from flightpose.core.geometry import rodrigues_to_matrix
from flightpose.estimate.fusion import PoseEstimate
from flightpose.measure.metrics import add
from flightpose.refine.config import RefineConfig
from flightpose.refine.edge_model import EdgeModel, RefineSpec
from flightpose.refine.refiner import Refiner
from flightpose.refine.solver import exp_so3 as _exp_so3
from sim_link.scene import SceneSampler, render_frame
from sim_link.target import PLY_SUBDIVISIONS, build_swisscube

D = build_swisscube().diameter
BAND_MM = 5.5  # the rails framing each face (sim_link.target), what the artifact's profile model carries


@pytest.fixture(scope="module")
def refiner() -> Refiner:
    mesh = build_swisscube(PLY_SUBDIVISIONS)  # the mesh a dataset's PLY holds
    return Refiner(EdgeModel.from_mesh(mesh.vertices, mesh.faces), band_mm=BAND_MM)


def _state(earth_behind: bool, depth_d: float):
    """A frame of the simulator's world at ``depth_d`` diameters, the Earth behind the target or not."""
    sampler = SceneSampler(seed=5)
    for index in range(200):
        for s in sampler.sequence(4, 2, index):
            e = np.asarray(s.earth_center_cam_km, float)
            t = np.asarray(s.t_mm, float)
            cos = float(e @ t) / (np.linalg.norm(e) * np.linalg.norm(t))
            behind = cos > math.cos(math.asin(6371.0 / np.linalg.norm(e)) * 0.8)
            lit = float(np.asarray(s.sun_dir_cam) @ -t) > 0.0  # a sunlit side faces the camera
            if behind == earth_behind and lit and abs(t[0]) < 0.3 * t[2] and abs(t[1]) < 0.3 * t[2]:
                return s._replace(t_mm=t / np.linalg.norm(t) * depth_d * D, blur_sigma_px=0.5)
    raise AssertionError("no such frame in 200 sequences")


def _perturbed(R, t, deg=3.0, range_frac=0.01, lateral_frac=0.005):
    axis = np.array([0.6, -0.48, 0.64])
    R1 = rodrigues_to_matrix(axis / np.linalg.norm(axis) * math.radians(deg)) @ R
    r = float(np.linalg.norm(t))
    side = np.cross(t, [0.0, 1.0, 0.0])
    t1 = t * (1.0 + range_frac) + side / np.linalg.norm(side) * lateral_frac * r
    return R1, t1


@pytest.mark.parametrize("earth_behind", [False, True], ids=["black", "earth"])
def test_converges_from_a_perturbed_pose_to_the_truth(refiner, earth_behind):
    """From the true pose turned by 3°, 1 % further and 0.5 % to the side, to < 0.02 d (ADD)."""
    frame = render_frame(_state(earth_behind, 3.0))
    pts = build_swisscube(PLY_SUBDIVISIONS).vertices
    R0, t0 = _perturbed(frame.R, frame.t_mm)
    assert add(R0, t0, frame.R, frame.t_mm, pts) / D > 0.03  # the start is well outside the goal
    res = refiner.refine(frame.image, frame.K, R0, t0)
    assert res.converged, res
    assert add(res.R, res.t, frame.R, frame.t_mm, pts) / D < 0.02
    assert np.all(np.isfinite(res.covariance)) and np.all(np.linalg.eigvalsh(res.covariance) > 0)


def test_the_profile_model_holds_the_range_of_a_far_target(refiner):
    """At 9 d (the rails ~2 px wide) the bare gradient peak follows the band's inner step; the profile
    model (``RefineSpec.edge_band_mm``) keeps the range to < 0.3 % under either blur."""
    bare = Refiner(refiner.model)
    errors = {"bare": [], "band": []}
    for blur in (0.3, 0.7):
        frame = render_frame(_state(False, 9.0)._replace(blur_sigma_px=blur))
        R0, t0 = _perturbed(frame.R, frame.t_mm)
        for name, r in (("bare", bare), ("band", refiner)):
            res = r.refine(frame.image, frame.K, R0, t0)
            assert res.converged, (name, blur, res)
            errors[name].append(abs(float(np.linalg.norm(res.t) / np.linalg.norm(frame.t_mm)) - 1.0))
    assert max(errors["band"]) < 0.003, errors
    assert sum(errors["band"]) < 0.6 * sum(errors["bare"]), errors


def test_the_jacobian_is_the_derivative_of_the_normal_offsets(refiner):
    frame = render_frame(_state(False, 2.0))
    R, t, K = frame.R, frame.t_mm, frame.K
    X, p, n, _ = refiner.silhouette(R, t, K, frame.image.shape[:2], 2.0)
    assert len(p) > 50
    J = refiner.jacobian(X, t, n, K)
    Xm = (X - t) @ R
    for k in range(6):
        step = np.zeros(6)
        step[k] = 1e-6 if k < 3 else 1e-3
        X2 = Xm @ (_exp_so3(step[:3]) @ R).T + t + step[3:]
        p2 = X2[:, :2] / X2[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
        numeric = np.einsum("ij,ij->i", p2 - p, n) / step[k]
        assert np.max(np.abs(numeric - J[:, k])) <= 1e-4 * np.max(np.abs(J[:, k]))


def test_the_compiled_projection_is_the_array_one(refiner):
    """``features.project_samples`` (compiled) against its numpy version: the silhouette samples of a
    near and a far pose, projected at a pose turned and moved off the one they were drawn at."""
    from flightpose.refine.features import project_samples, project_samples_numpy

    for depth in (1.5, 6.0):
        frame = render_frame(_state(False, depth))
        samples = refiner.features.samples(frame.R, frame.t_mm, frame.K, frame.image.shape[:2], 2.0)
        R = _exp_so3(np.radians([2.0, -1.0, 3.0])) @ frame.R
        t = frame.t_mm * 1.02 + np.array([5.0, -3.0, 0.0])
        got = project_samples(samples, R, t, frame.K)
        want = project_samples_numpy(samples, R, t, frame.K)
        assert len(got[1]) > 50
        for a, b in zip(got, want, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)


def test_the_compiled_edge_samples_are_the_array_ones(refiner):
    """``SilhouetteFeatures._edge_samples`` (compiled) against its numpy version: the samples drawn at a
    near, a far and an unlit-side pose, the same points, edges and end points (shading judged or not)."""
    f = refiner.features
    for depth, unlit in ((1.5, False), (6.0, False), (2.5, True)):
        frame = render_frame(_state(unlit, depth))
        R = _exp_so3(np.radians([1.0, 2.0, -1.0])) @ frame.R
        for image in (None, frame.image):
            level = None if image is None else np.ascontiguousarray(image.mean(2).astype(np.float32) / 255.0)
            Xc, uv, mask, e, seen_face, outline = f._sampled_edges(
                R, frame.t_mm, frame.K, frame.mask.shape, level, {}
            )
            args = (R, frame.t_mm, frame.K, Xc, uv, mask, e, seen_face, outline, 2.0)
            got, want = f._edge_samples(*args), f._edge_samples_numpy(*args)
            assert len(got[0]) > 50
            for a, b in zip(got, want, strict=True):
                np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)


def test_a_hidden_edge_is_never_sampled(refiner):
    """Every sample lies on the rendered silhouette: the renderer's own mask is empty just outside it and
    full just inside — a contour edge behind the body, or hidden by another part, gives no sample."""
    for depth in (1.5, 4.0):
        frame = render_frame(_state(False, depth))
        _, p, n, _ = refiner.silhouette(frame.R, frame.t_mm, frame.K, frame.image.shape[:2], 1.0)
        assert len(p) > 50
        probe = refiner.config.outer_px  # how far out the silhouette test looks
        out = np.floor(p + probe * n).astype(int)
        inn = np.floor(p - probe * n).astype(int)
        assert not frame.mask[out[:, 1], out[:, 0]].any()
        assert frame.mask[inn[:, 1], inn[:, 0]].mean() > 0.97  # all but where a thin part ends
    # the model: every edge of the mesh's hidden side at this pose has no sample
    frame = render_frame(_state(False, 4.0))
    model = refiner.model
    X, p, n, eid = refiner.silhouette(frame.R, frame.t_mm, frame.K, frame.image.shape[:2], 1.0)
    Xc = model.vertices @ frame.R.T + frame.t_mm
    front = np.einsum("ij,ij->i", model.face_normals @ frame.R.T, Xc[model.faces].mean(1)) < 0
    both_hidden = ~front[model.edge_faces[:, 0]] & ~front[model.edge_faces[:, 1]]
    assert not both_hidden[eid].any()


def test_a_frame_without_the_target_does_not_converge(refiner, monkeypatch):
    """... after every restart, each counted in ``starts``: the first, the range hypotheses, the turns."""
    frame = render_frame(_state(False, 3.0))
    black = np.zeros_like(frame.image)
    fitted = []
    one = Refiner._refine_one
    monkeypatch.setattr(Refiner, "_refine_one", lambda self, *a, **k: fitted.append(1) or one(self, *a, **k))
    res = refiner.refine(black, frame.K, frame.R, frame.t_mm)
    c = refiner.config
    assert not res.converged
    assert res.starts == len(fitted) == 1 + len(c.range_hypotheses) + len(c.rotation_hypotheses)
    assert refiner.refine(black, frame.K, frame.R, frame.t_mm, restarts=False).starts == 1


def test_the_pipeline_keeps_the_network_pose_when_the_refinement_does_not_converge(refiner):
    """No harm: a refinement that does not converge leaves the network's pose and covariance as they
    were, marked; one that converges replaces them, marked."""
    from flightpose.estimate.pipeline import Estimator, RunningCost
    from flightpose.estimate.record import FrameRecord

    frame = render_frame(_state(False, 3.0))
    R0, t0 = _perturbed(frame.R, frame.t_mm)
    est = PoseEstimate("ok", R0, t0, covariance=np.eye(6))
    stub = SimpleNamespace(
        refiner=refiner, refine_cost=RunningCost(), fovea_config=SimpleNamespace(deadline_margin=1.2)
    )
    record = FrameRecord(pose_from="fovea")
    kept = Estimator.refined(stub, np.zeros_like(frame.image), frame.K, est, record)
    assert kept is est and record.refine_skipped == "not_converged" and record.pose_from == "fovea"
    assert record.refine_starts == 17  # the first, 4 range hypotheses, 12 turns: none converged
    record = FrameRecord(pose_from="fovea")
    better = Estimator.refined(stub, frame.image, frame.K, est, record)
    assert record.pose_from == "refined" and record.refine_start == "fovea" and not record.refine_skipped
    assert record.refine_starts >= 1
    assert not np.allclose(better.covariance, est.covariance)
    # a deadline that cannot afford it skips it, marked, and the cost estimate decays meanwhile
    stub.refine_cost.mean = 1.0
    record = FrameRecord(pose_from="fovea")
    assert Estimator.refined(stub, frame.image, frame.K, est, record, left_s=0.5) is est
    assert record.refine_skipped == "deadline" and stub.refine_cost.mean == pytest.approx(0.9)


def test_the_spec_round_trips_through_the_artifact_metadata(refiner):
    spec = refiner.model.to_spec(edge_bias=[(100.0, 0.2), (200.0, 0.0)])
    again = RefineSpec.model_validate_json(spec.model_dump_json())
    model = EdgeModel.from_spec(again)
    assert np.allclose(model.vertices, refiner.model.vertices, atol=1e-4)
    assert np.array_equal(model.edges, refiner.model.edges)
    r = Refiner.from_spec(again, RefineConfig())
    assert r.bias_px(np.diag([100.0 / r.diameter, 1.0, 1.0]), np.array([0.0, 0.0, 1.0])) == pytest.approx(0.2)


def test_the_edge_model_finds_the_body_and_its_parts(refiner):
    m = refiner.model
    assert m.part_convex.all()  # body, four tapes, lens, connector: each convex
    assert len(m.part_convex) == 7
    # the body (the part of most vertices): its box edges are contour candidates, split where the
    # panel grid meets them (4 segments each), and the coplanar grid inside a panel is not
    body = int(np.argmax(np.bincount(m.vertex_part)))
    on_body = m.vertex_part[m.edges[:, 0]] == body
    assert on_body.sum() == 12 * PLY_SUBDIVISIONS


def _black_frames(n: int, seed: int = 11):
    """``n`` simulator frames with black space behind a sunlit target, at 2–6 diameters."""
    sampler, rng, out = SceneSampler(seed=seed), np.random.default_rng(seed), []
    for index in range(400):
        for s in sampler.sequence(4, 2, index)[:1]:
            e, t = np.asarray(s.earth_center_cam_km, float), np.asarray(s.t_mm, float)
            cos = float(e @ t) / (np.linalg.norm(e) * np.linalg.norm(t))
            if (
                cos > math.cos(math.asin(6371.0 / np.linalg.norm(e)))
                or float(np.asarray(s.sun_dir_cam) @ -t) <= 0
            ):
                continue
            depth = rng.uniform(2.0, 6.0) * D
            out.append(render_frame(s._replace(t_mm=t / np.linalg.norm(t) * depth)))
            if len(out) == n:
                return out
    raise AssertionError(f"only {len(out)} black-background frames in 400 sequences")


def test_the_refined_covariance_is_the_posterior_and_calibrates_to_a_consistent_nees(refiner):
    """The refined pose fuses the start's Gaussian with the edges: its covariance is below the start's.
    Starts drawn from a stated covariance (2° per axis, 1 % of range per axis), scales fitted on half
    of the frames (``export.covariance.fit_covariance_scales``, as ``export.refine_spec --calibrate``
    does): on the other half the 6-DoF NEES median is χ²(6)'s (5.35) within a factor of 3."""
    from export.covariance import fit_covariance_scales
    from flightpose.track.consistency import nees, pose_error

    rng = np.random.default_rng(4)
    errors, covs = [], []
    for frame in _black_frames(24):
        r = float(np.linalg.norm(frame.t_mm))
        cov0 = np.diag([math.radians(2.0) ** 2] * 3 + [(0.01 * r) ** 2] * 3)
        e0 = rng.multivariate_normal(np.zeros(6), cov0)
        R0, t0 = _exp_so3(-e0[:3]) @ frame.R, frame.t_mm - e0[3:]  # so that pose_error(truth, start) = e0
        assert np.allclose(pose_error(frame.R, frame.t_mm, R0, t0), e0, atol=1e-9)
        res = refiner.refine(frame.image, frame.K, R0, t0, cov0)
        if not res.converged:
            continue
        assert np.all(np.linalg.eigvalsh(cov0 - res.covariance) > -1e-12 * np.abs(cov0).max())
        errors.append(pose_error(frame.R, frame.t_mm, res.R, res.t))
        covs.append(res.covariance)
    assert len(errors) >= 18, len(errors)
    E, C = np.array(errors), np.array(covs)
    (a, b), _, _ = fit_covariance_scales(E[::2], C[::2], "per_block")
    d = np.sqrt([a] * 3 + [b] * 3)
    held = [nees(e, c * np.outer(d, d)) for e, c in zip(E[1::2], C[1::2], strict=True)]
    assert 5.35 / 3 < np.median(held) < 5.35 * 3, (a, b, np.median(held))


def test_restarts_stop_at_the_deadline(refiner):
    """A start that does not converge tries the range hypotheses only while the deadline leaves the
    time the first start took; the result says when it stopped for time."""
    import time

    frame = render_frame(_state(False, 3.0))
    black = np.zeros_like(frame.image)
    res = refiner.refine(black, frame.K, frame.R, frame.t_mm, deadline=time.perf_counter())
    assert not res.converged and res.out_of_time and res.hypothesis == 1.0
    res = refiner.refine(black, frame.K, frame.R, frame.t_mm)
    assert not res.out_of_time


def test_the_deadline_bounds_the_fit_itself(refiner):
    """Past its deadline a start runs no further iteration: scored where it stands, marked out of time."""
    import time

    frame = render_frame(_state(False, 3.0))
    R0, t0 = _perturbed(frame.R, frame.t_mm)
    res = refiner.refine(frame.image, frame.K, R0, t0, deadline=time.perf_counter() - 1.0)
    assert res.out_of_time and res.iterations == 0 and res.hypothesis == 1.0
    free = refiner.refine(frame.image, frame.K, R0, t0)
    assert not free.out_of_time and free.iterations > 0 and free.converged


def test_the_spec_refuses_another_version_and_bad_scales(refiner):
    spec = refiner.model.to_spec(edge_bias=[])
    with pytest.raises(ValueError, match="version"):
        Refiner.from_spec(spec.model_copy(update={"version": 1}))
    with pytest.raises(ValueError, match="covariance_scales"):
        Refiner(refiner.model, covariance_scales=(0.0, 1.0))


def test_an_unlit_side_is_outlined_by_its_creases_and_the_fit_still_converges(refiner):
    """A body side as dark as the space behind it (painted out of a rendered frame) is judged unseen:
    its outer edges are not sampled, its creases with the lit sides are; and the fit from a perturbed
    pose still lands within 0.02 d (with the side's silhouette sampled, it would pull onto the crease)."""
    import cv2

    m = refiner.model
    body = int(np.argmax(np.bincount(m.vertex_part)))

    def look(frame):
        R, t, K = frame.R, frame.t_mm, frame.K
        Xc = m.vertices @ R.T + t
        uv = Xc[:, :2] / Xc[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
        front = np.einsum("ij,ij->i", m.face_normals @ R.T, Xc[m.faces].mean(1)) < 0
        sides = np.unique(m.face_region[front & (m.vertex_part[m.faces[:, 0]] == body)])

        def unseen_in(image):
            grey = refiner.lut[cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)]
            return refiner._unseen_regions(grey, uv, Xc, front, refiner.mask(uv, grey.shape)), grey

        return uv, front, sides, unseen_in

    for frame in _black_frames(12, seed=3):
        uv, front, sides, unseen_in = look(frame)
        lit = [int(r) for r in sides if not unseen_in(frame.image)[0][r]]
        if len(lit) >= 2:
            break
    else:
        raise AssertionError("no frame with two lit sides")

    def paint(image, region, value):
        for tri in m.faces[front & (m.face_region == region)]:
            cv2.fillConvexPoly(image, np.round(uv[tri] * 16 - 8).astype(np.int32), value, cv2.LINE_8, 4)
        return image

    px = {r: int(paint(np.zeros(frame.image.shape[:2], np.uint8), r, 1).sum()) for r in lit}
    dark = min(px, key=px.get)  # the lit side that covers the fewest pixels goes dark
    image = paint(frame.image.copy(), dark, (0, 0, 0))
    unseen, grey = unseen_in(image)
    assert unseen[dark] and not unseen[[r for r in lit if r != dark]].any()
    eid = refiner.samples(frame.R, frame.t_mm, frame.K, grey.shape, 2.0, grey)[-1]
    on_dark = (m.face_region[m.edge_faces[eid]] == dark).any(axis=1)
    lit_too = np.isin(m.face_region[m.edge_faces[eid]], [r for r in lit if r != dark]).any(axis=1)
    assert on_dark.any() and lit_too[on_dark].all()  # the dark side only through its creases with lit sides
    R0, t0 = _perturbed(frame.R, frame.t_mm)
    res = refiner.refine(image, frame.K, R0, t0)
    assert res.converged and add(res.R, res.t, frame.R, frame.t_mm, m.vertices) / D < 0.02


def test_a_lit_side_the_colour_of_the_sky_behind_it_is_seen_by_its_rails(refiner):
    """The Earth behind the target can have the colour of a side's panels: the side's mean is then the
    background's, while its rails still outline it. Judged by the mean colour that side was unseen (its
    outer edges left out, the fit pulled nearer); by its interior's 85th-percentile contrast it is seen,
    and the fit from a perturbed pose lands within 0.02 d."""
    import cv2

    m = refiner.model
    body = int(np.argmax(np.bincount(m.vertex_part)))
    for frame in _black_frames(12, seed=3):
        R, t, K = frame.R, frame.t_mm, frame.K
        Xc = m.vertices @ R.T + t
        uv = Xc[:, :2] / Xc[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
        front = np.einsum("ij,ij->i", m.face_normals @ R.T, Xc[m.faces].mean(1)) < 0
        grey = refiner.lut[cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY)]
        unseen = refiner._unseen_regions(grey, uv, Xc, front, refiner.mask(uv, grey.shape))
        sides = [int(r) for r in np.unique(m.face_region[front & (m.vertex_part[m.faces[:, 0]] == body)])]
        lit = [r for r in sides if not unseen[r]]
        if len(lit) >= 2:
            break
    else:
        raise AssertionError("no frame with two lit sides")

    def pixels(region):
        out = np.zeros(frame.image.shape[:2], np.uint8)
        for tri in m.faces[front & (m.face_region == region)]:
            cv2.fillConvexPoly(out, np.round(uv[tri] * 16 - 8).astype(np.int32), 1, cv2.LINE_8, 4)
        return out.astype(bool)

    side = max(lit, key=lambda r: int(pixels(r).sum()))  # the largest lit side: its colour is the sky's
    image = frame.image.copy()
    sky = refiner.mask(uv, grey.shape) == 0
    image[sky] = np.round(frame.image[pixels(side)].reshape(-1, 3).mean(0)).astype(np.uint8)
    grey = refiner.lut[cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)]
    by_mean = Refiner(m, replace(refiner.config, unseen_percentile=None), band_mm=BAND_MM)
    assert by_mean._unseen_regions(grey, uv, Xc, front, refiner.mask(uv, grey.shape))[side]
    assert not refiner._unseen_regions(grey, uv, Xc, front, refiner.mask(uv, grey.shape))[side]
    R0, t0 = _perturbed(frame.R, frame.t_mm)
    res = refiner.refine(image, frame.K, R0, t0)
    assert res.converged and add(res.R, res.t, frame.R, frame.t_mm, m.vertices) / D < 0.02


def _face_on_with_dark_sides(depth_d: float = 6.0, tilt_deg=(3.0, -2.0)):
    """A frame of the body seen nearly face-on, lit from behind the camera, so its sides are dark
    against black space; with the start a network might give: the tilt mirrored (other sides show)
    and 2 % further."""
    Rx = lambda a: rodrigues_to_matrix(np.array([math.radians(a), 0.0, 0.0]))  # noqa: E731
    Ry = lambda a: rodrigues_to_matrix(np.array([0.0, math.radians(a), 0.0]))  # noqa: E731
    face_on = Rx(180.0)
    t = np.array([0.05, -0.03, 1.0]) * depth_d * D
    R = Rx(tilt_deg[0]) @ Ry(tilt_deg[1]) @ face_on
    state = _state(False, depth_d)._replace(R=R, t_mm=t, sun_dir_cam=-t / np.linalg.norm(t))
    return render_frame(state), Rx(-tilt_deg[0]) @ Ry(-tilt_deg[1]) @ face_on, t * 1.02


def test_a_face_on_box_with_dark_sides_is_held_in_its_true_basin_by_the_alternative_starts(refiner):
    """Seen face-on with unlit sides, the box has two self-consistent fits: the dark sides where they
    are, or turned so that other sides show, at a longer range (the lit side's outline matched by the
    silhouette). From a start tilted the wrong way, held there by a prior on its rotation at the start's
    full weight, the first fit lands in the second (range + 4 % or more); the alternative starts find the
    first, which scores higher, and keep it. At a network start's prior weight
    (``prior_rotation_scale``) the first fit alone already keeps the range and lands within 0.1 d. The edges alone: the region term tells
    the dark sides from black space, and its first fit keeps the true basin (checked last)."""
    frame, R0, t0 = _face_on_with_dark_sides()
    pts = build_swisscube(PLY_SUBDIVISIONS).vertices
    full = RefineConfig(prior_rotation_scale=1.0, region_temperature=None)
    single = Refiner(refiner.model, replace(full, alternative_starts=()), band_mm=BAND_MM)
    wrong = single.refine(frame.image, frame.K, R0, t0)
    assert wrong.converged and wrong.score < single.config.alternatives_below
    assert np.linalg.norm(wrong.t) / np.linalg.norm(frame.t_mm) - 1.0 > 0.04
    assert add(wrong.R, wrong.t, frame.R, frame.t_mm, pts) / D > 0.1
    alternatives = Refiner(refiner.model, full, band_mm=BAND_MM)
    res = alternatives.refine(frame.image, frame.K, R0, t0)
    assert res.converged and res.alternative and res.score >= wrong.score + full.alternative_margin
    assert add(res.R, res.t, frame.R, frame.t_mm, pts) / D < 0.05
    # from a track's prediction (no restarts) the first fit is the answer, unless the loop asks for the
    # alternatives (FlightLoop's track_alternatives): then the track is brought back to the true basin
    assert not alternatives.refine(frame.image, frame.K, R0, t0, restarts=False).alternative
    tracked = alternatives.refine(frame.image, frame.K, R0, t0, restarts=False, try_alternatives=True)
    assert tracked.converged and tracked.alternative
    assert add(tracked.R, tracked.t, frame.R, frame.t_mm, pts) / D < 0.05
    # the network start's weaker rotation prior: the first fit alone
    first = Refiner(
        refiner.model, replace(full, prior_rotation_scale=0.1, alternative_starts=()), band_mm=BAND_MM
    )
    held = first.refine(frame.image, frame.K, R0, t0)
    assert held.converged and abs(np.linalg.norm(held.t) / np.linalg.norm(frame.t_mm) - 1.0) < 0.01
    assert add(held.R, held.t, frame.R, frame.t_mm, pts) / D < 0.1
    # with the region term, the first fit at the full prior already keeps the true basin
    region = Refiner(
        refiner.model, replace(full, region_temperature=3.0, alternative_starts=()), band_mm=BAND_MM
    )
    kept = region.refine(frame.image, frame.K, R0, t0)
    assert kept.converged and abs(np.linalg.norm(kept.t) / np.linalg.norm(frame.t_mm) - 1.0) < 0.01
    assert add(kept.R, kept.t, frame.R, frame.t_mm, pts) / D < 0.05


def test_a_start_turned_out_of_the_basin_is_found_by_a_turned_start(refiner):
    """A start 28° off in the image plane lies outside the fit's basin (no range hypothesis converges
    from it); the turned starts (``rotation_hypotheses``) reach the truth, marked ``turned``."""
    frame = render_frame(_state(False, 2.0))
    pts = build_swisscube(PLY_SUBDIVISIONS).vertices
    R0 = _exp_so3(np.radians([0.0, 0.0, 28.0])) @ frame.R
    t0 = frame.t_mm * 1.01
    none = Refiner(refiner.model, RefineConfig(rotation_hypotheses=()), band_mm=BAND_MM)
    lost = none.refine(frame.image, frame.K, R0, t0)
    assert not lost.converged and not lost.turned
    res = refiner.refine(frame.image, frame.K, R0, t0)
    assert res.converged and res.turned, res
    assert add(res.R, res.t, frame.R, frame.t_mm, pts) / D < 0.05
    # from a track's prediction (no restarts) nothing is turned
    assert not refiner.refine(frame.image, frame.K, R0, t0, restarts=False).turned


def test_a_network_start_prior_weighs_its_rotation_less(refiner):
    """``prior_rotation_scale`` scales the rotation block of the start's information (σ × 1/√scale); the
    translation block and the cross terms' translation side keep their weight."""
    rng = np.random.default_rng(4)
    A = rng.normal(size=(6, 6))
    cov = A @ A.T + 6.0 * np.eye(6)
    t0 = np.array([0.0, 0.0, 1000.0])
    full = refiner.prior_information(t0, cov)
    scaled = refiner.prior_information(t0, cov, 0.1)
    np.testing.assert_allclose(full, np.linalg.inv(cov), rtol=1e-9)
    np.testing.assert_allclose(scaled[:3, :3], 0.1 * full[:3, :3], rtol=1e-12)
    np.testing.assert_allclose(scaled[3:, 3:], full[3:, 3:], rtol=1e-12)
    np.testing.assert_allclose(scaled[:3, 3:], math.sqrt(0.1) * full[:3, 3:], rtol=1e-12)


def test_a_fit_that_scores_well_tries_no_alternative_start(refiner, monkeypatch):
    frame = render_frame(_state(False, 3.0))
    R0, t0 = _perturbed(frame.R, frame.t_mm)
    starts = []
    one = Refiner._refine_one
    monkeypatch.setattr(Refiner, "_refine_one", lambda self, *a, **k: starts.append(1) or one(self, *a, **k))
    res = refiner.refine(frame.image, frame.K, R0, t0)
    assert res.converged and res.score >= refiner.config.alternatives_below and len(starts) == 1
    assert res.starts == 1


def test_a_refinement_from_the_track_is_fused_as_the_edges_alone():
    """The refinement started from the filter's prediction is the MAP of prediction and edges; the
    filter fuses the edges' information alone (``EdgeInformation``), so its update lands on that MAP
    with the posterior covariance — the prediction is not counted twice — even where the edges leave a
    direction free."""
    from flightpose.core.so3 import so3_exp
    from flightpose.track.consistency import pose_error
    from flightpose.track.filter import Tracker
    from flightpose.track.inputs import Measurement, edge_information

    rng = np.random.default_rng(2)
    tracker = Tracker()
    tracker.update(  # mm and (rad, mm), as everything the filter takes
        0.0,
        Measurement(
            so3_exp([0.3, -0.2, 0.1]), np.array([100.0, -50.0, 1200.0]), np.diag([1e-4] * 3 + [1.0] * 3)
        ),
    )
    pred = tracker.predict(0.2)
    P0 = pred.covariance
    mm = np.array([1.0, 1.0, 1.0, 1e3, 1e3, 1e3])
    A = rng.normal(size=(6, 5))  # rank 5: one direction the edges leave free
    info = A @ A.T / np.outer(mm, mm) * 1e5  # over (rad, mm)
    z = np.array([4e-3, -2e-3, 3e-3, 0.8, -0.6, 1.6])  # where the edges alone put the pose
    delta = np.linalg.solve(np.linalg.inv(P0) + info, info @ z)  # the MAP's step from the prediction
    R_map, t_map = so3_exp(delta[:3]) @ pred.R, pred.t + delta[3:]
    r = tracker.update(0.2, edge_information(R_map, t_map, info, P0))
    assert r.accepted and not r.gated_out
    err = pose_error(R_map, t_map, r.R, r.t)
    assert np.all(np.abs(err[:3]) < 1e-6) and np.all(np.abs(err[3:]) < 1e-4), err
    posterior = np.linalg.inv(np.linalg.inv(P0) + info)
    np.testing.assert_allclose(r.covariance, posterior, rtol=1e-6, atol=1e-9)
    # a refinement weighed against a wider prior than the filter's (``Refiner.track_prior``): its MAP
    # lies nearer the edges, and the filter recovers the same edges' information from it
    wide = P0 + np.diag([0.0] * 3 + [25.0] * 3)
    delta_w = np.linalg.solve(np.linalg.inv(wide) + info, info @ z)
    tracker_w = Tracker()
    tracker_w.update(
        0.0,
        Measurement(
            so3_exp([0.3, -0.2, 0.1]), np.array([100.0, -50.0, 1200.0]), np.diag([1e-4] * 3 + [1.0] * 3)
        ),
    )
    r_w = tracker_w.update(
        0.2, edge_information(so3_exp(delta_w[:3]) @ pred.R, pred.t + delta_w[3:], info, wide)
    )
    err = pose_error(R_map, t_map, r_w.R, r_w.t)  # the same update as from the filter's own prior
    assert np.all(np.abs(err[:3]) < 1e-6) and np.all(np.abs(err[3:]) < 1e-4), err
    np.testing.assert_allclose(r_w.covariance, posterior, rtol=1e-6, atol=1e-9)


def test_the_estimator_refines_from_the_track_without_the_network_and_falls_back_when_lost(refiner):
    from flightpose.estimate.pipeline import Estimator, RunningCost

    frame = render_frame(_state(False, 3.0))
    R0, t0 = _perturbed(frame.R, frame.t_mm, deg=1.0, range_frac=0.005, lateral_frac=0.002)
    cov0 = np.diag([math.radians(1.0) ** 2] * 3 + [(0.005 * np.linalg.norm(t0)) ** 2] * 3)
    stub = SimpleNamespace(refiner=refiner, refine_cost=RunningCost())
    bar = refiner.config.min_score  # the loop's (FlightLoop.hold_score's default)
    est, record, result = Estimator.refine_from_prior(
        stub, frame.image, frame.K, (R0, t0, cov0), min_score=bar
    )
    assert (
        est.ok
        and record.pose_from == "refined"
        and record.refine_start == "track"
        and record.placed_by == "track"
    )
    assert record.times["session"] == 0.0 and record.times["fovea_session"] == 0.0  # no network pass
    assert add(est.R, est.t, frame.R, frame.t_mm, refiner.model.vertices) / D < 0.02
    # the refinement's result: what the loop's filter fuses of it (its edges alone)
    from flightpose.track.inputs import edge_information

    np.testing.assert_array_equal(result.t, est.t)
    assert edge_information(result.R, result.t, result.information, cov0) is not None
    # a frame where the refinement loses the target: the caller runs the network
    black = np.zeros_like(frame.image)
    assert Estimator.refine_from_prior(stub, black, frame.K, (R0, t0, cov0), min_score=bar) is None


def test_the_track_path_keeps_the_filter_prior_at_its_own_weight(refiner, monkeypatch):
    """A refinement from a track's prediction weighs the prediction's rotation by
    ``track_prior_rotation_scale`` (the filter's own covariance), one from a network pose by
    ``prior_rotation_scale``: the prior information each start's fit receives says which."""
    from flightpose.estimate.pipeline import Estimator, RunningCost

    frame = render_frame(_state(False, 3.0))
    R0, t0 = _perturbed(frame.R, frame.t_mm, deg=1.0, range_frac=0.005, lateral_frac=0.002)
    cov0 = np.diag([math.radians(1.0) ** 2] * 3 + [(0.005 * np.linalg.norm(t0)) ** 2] * 3)
    seen = []
    one = Refiner._refine_one
    monkeypatch.setattr(
        Refiner,
        "_refine_one",
        lambda self, im, K, R, t, info=None, **k: seen.append(info) or one(self, im, K, R, t, info, **k),
    )
    c = refiner.config
    assert c.prior_rotation_scale < 1.0 and c.track_prior_rotation_scale == 1.0
    stub = SimpleNamespace(refiner=refiner, refine_cost=RunningCost())
    Estimator.refine_from_prior(stub, frame.image, frame.K, (R0, t0, cov0), min_score=c.min_score)
    np.testing.assert_allclose(
        seen[0], refiner.prior_information(t0, refiner.track_prior(t0, cov0), 1.0), rtol=1e-9
    )
    seen.clear()
    refiner.refine(frame.image, frame.K, R0, t0, cov0)
    np.testing.assert_allclose(
        seen[0], refiner.prior_information(t0, cov0, c.prior_rotation_scale), rtol=1e-9
    )


def test_a_target_smaller_than_the_calibration_is_not_refined(refiner):
    """The edge bias holds for the apparent sizes it was measured on: a target smaller than the table's
    smallest (by more than one step) is not refined, and says why."""
    frame = render_frame(_state(False, 3.0))
    size = float(frame.K[0, 0]) * refiner.diameter / float(frame.t_mm[2])
    small = Refiner(refiner.model, edge_bias=[(2.0 * size, 0.1), (3.0 * size, 0.0)])
    res = small.refine(frame.image, frame.K, frame.R, frame.t_mm)
    assert not res.converged and res.skipped == "too_small" and res.iterations == 0 and res.starts == 0
    fits = Refiner(refiner.model, edge_bias=[(size, 0.0), (2.0 * size, 0.0)])
    assert fits.refine(frame.image, frame.K, frame.R, frame.t_mm).converged


def test_a_start_of_known_small_uncertainty_is_fitted_at_full_resolution_only(refiner):
    """sized_by_prior: the pyramid starts no coarser than the start's covariance needs. A prediction
    good to a tenth of a degree and half a millimetre (a 60 Hz track) fits on the finest level alone
    and still reaches the truth; a start as uncertain as the network's keeps the coarse levels."""
    frame = render_frame(_state(False, 3.0))
    pts = build_swisscube(PLY_SUBDIVISIONS).vertices
    R0, t0 = _perturbed(frame.R, frame.t_mm, deg=0.3, range_frac=0.001, lateral_frac=0.0005)
    r = float(np.linalg.norm(t0))
    tight = np.diag([math.radians(0.15) ** 2] * 3 + [(0.0008 * r) ** 2] * 3)
    loose = np.diag([math.radians(4.0) ** 2] * 3 + [(0.02 * r) ** 2] * 3)
    assert refiner.prior_extent_px(frame.K, t0, tight) < refiner.config.search_px
    assert refiner.prior_extent_px(frame.K, t0, None) is None
    full = refiner._levels(frame.K, t0)
    assert len(full) > 1  # at 3 d the size-based schedule has coarse levels
    ext = refiner.prior_extent_px(frame.K, t0, tight)
    assert refiner._levels(frame.K, t0, ext) == full[-1:]
    assert refiner._levels(frame.K, t0, refiner.prior_extent_px(frame.K, t0, loose)) == full
    res = refiner.refine(frame.image, frame.K, R0, t0, tight, restarts=False, sized_by_prior=True)
    assert res.converged and res.levels == tuple(full[-1:]), res
    assert add(res.R, res.t, frame.R, frame.t_mm, pts) / D < 0.02


def test_a_track_prior_is_no_surer_of_the_range_than_the_floor():
    """``Refiner.track_prior``: the prediction's covariance with its variance along the line of sight
    raised to (``track_prior_range_floor`` · range)², the rest as it was; a wider one unchanged."""
    from flightpose.refine.solver import range_floored

    t = np.array([300.0, -200.0, 1500.0])
    r, u = np.linalg.norm(t), t / np.linalg.norm(t)
    cov = np.diag([1e-4] * 3 + [4.0, 9.0, 16.0])
    out = range_floored(cov, t, 0.01)
    assert math.isclose(float(u @ out[3:, 3:] @ u), (0.01 * r) ** 2, rel_tol=1e-9)
    side = np.cross(u, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    assert math.isclose(float(side @ out[3:, 3:] @ side), float(side @ cov[3:, 3:] @ side), rel_tol=1e-9)
    np.testing.assert_array_equal(out[:3], cov[:3])
    assert range_floored(cov, t, 1e-4) is cov and range_floored(cov, t, None) is cov
    np.testing.assert_array_equal(cov, np.diag([1e-4] * 3 + [4.0, 9.0, 16.0]))  # not written


def test_a_track_prior_is_no_surer_of_the_rotation_than_the_floor(refiner):
    """``solver.rotation_floored``: the rotation block's variance raised to ``floor_deg``² on every axis
    it is surer on (its eigenvectors kept), wider axes and the translation block as they were; flooring
    twice is flooring once; ``Refiner.track_prior`` applies it after the range floor."""
    from flightpose.refine.solver import range_floored, rotation_floored

    a = math.radians(1.0)
    Q, _ = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))
    rot = Q @ np.diag([a**2, (2 * a) ** 2, (6 * a) ** 2]) @ Q.T
    cov = np.zeros((6, 6))
    cov[:3, :3] = rot
    cov[3:, 3:] = np.diag([4.0, 9.0, 16.0])
    cov[:3, 3:] = 1e-4
    cov[3:, :3] = 1e-4
    out = rotation_floored(cov, 3.0)
    lam, V = np.linalg.eigh(out[:3, :3])
    np.testing.assert_allclose(lam, [(3 * a) ** 2, (3 * a) ** 2, (6 * a) ** 2], rtol=1e-9)
    np.testing.assert_allclose(abs(V[:, 2] @ Q[:, 2]), 1.0, rtol=1e-9)  # the wide axis where it was
    np.testing.assert_array_equal(out[3:], cov[3:])
    np.testing.assert_array_equal(out[:3, 3:], cov[:3, 3:])
    assert rotation_floored(out, 3.0) is out  # idempotent
    assert rotation_floored(cov, None) is cov and rotation_floored(cov, 0.5) is cov
    np.testing.assert_array_equal(cov[:3, :3], rot)  # not written

    t = np.array([300.0, -200.0, 1500.0])
    want = rotation_floored(range_floored(cov, t, refiner.config.track_prior_range_floor), 3.0)
    assert refiner.config.track_prior_rotation_floor_deg == 3.0
    np.testing.assert_allclose(refiner.track_prior(t, cov), want, rtol=1e-12)


def test_a_far_track_prior_too_sure_of_the_range_does_not_hold_the_fit_there(refiner):
    """A filter that has tracked a while is surer of the range (~0.5 %) than a far frame's edges allow;
    started 5 % too far at 9 d with that prior, the fit stays ~4.5 % too far, with the prior's range σ
    floored at 1 % (the default) it comes a third of the way back in one frame."""
    from flightpose.estimate.pipeline import Estimator, RunningCost

    frame = render_frame(_state(False, 9.0))
    r = float(np.linalg.norm(frame.t_mm))
    t0 = frame.t_mm * 1.05
    u = t0 / np.linalg.norm(t0)
    cov0 = np.diag([math.radians(1.0) ** 2] * 3 + [(0.001 * r) ** 2] * 3)
    cov0[3:, 3:] += np.outer(u, u) * (0.005 * r) ** 2
    ranges = {}
    for floor in (None, refiner.config.track_prior_range_floor):
        floored = Refiner(
            refiner.model, replace(refiner.config, track_prior_range_floor=floor), band_mm=BAND_MM
        )
        stub = SimpleNamespace(refiner=floored, refine_cost=RunningCost())
        got = Estimator.refine_from_prior(stub, frame.image, frame.K, (frame.R, t0, cov0), min_score=0.55)
        ranges[floor] = float(np.linalg.norm(got[0].t)) / r
    assert ranges[None] > 1.04  # measured 1.0455
    assert ranges[refiner.config.track_prior_range_floor] < 1.036  # measured 1.0337


def test_a_warmed_refiner_compiles_nothing_at_its_first_frames(refiner):
    """``edge_search.warm`` (run when a refiner is built) covers every kind of array a refinement hands the
    kernels: colour and grey frames, writable and read-only (a raw frame is a view of its message), near
    and far — no kernel gains a signature (a compilation, seconds, at a flight frame)."""
    from flightpose.refine import edge_kernels

    kernels = [getattr(edge_kernels, name) for name in edge_kernels.__all__]
    before = [len(k.signatures) for k in kernels]
    for depth in (1.5, 6.0):
        frame = render_frame(_state(False, depth))
        grey = np.ascontiguousarray(frame.image[..., 1])
        for image in (frame.image, grey):
            fixed = image.copy()
            fixed.setflags(write=False)
            for view in (image, fixed):
                R0, t0 = _perturbed(frame.R, frame.t_mm)
                refiner.refine(view, frame.K, R0, t0)
    assert [len(k.signatures) for k in kernels] == before
