"""The estimator's record of a frame (flightpose.estimate.record): its path fields take only the values
their types list, the service counts and the wire carries every one of them, and its stage times are
telemetry's stages, which the wire's StageTimes message is built from."""

import ast
import math
import typing
from pathlib import Path

import pytest

from flightpose.core.status import PoseFrom
from flightpose.estimate.record import (
    FOVEA_STAGES,
    FoveaSkipped,
    FrameRecord,
    PlacedBy,
    RefineSkipped,
    RefineStart,
    WideStatus,
)
from flightpose.wire import protocol as P
from flightpose.wire import telemetry as T

RUNTIME = Path(__file__).resolve().parents[1] / "flightpose"
#: the record's typed path fields and the values their types allow
TYPED = {
    "pose_from": PoseFrom,
    "fovea_skipped": FoveaSkipped,
    "placed_by": PlacedBy,
    "wide_status": WideStatus,
    "refine_start": RefineStart,
    "refine_skipped": RefineSkipped,
}


def values(literal) -> set[str]:
    """A Literal's values, nested Literals (and a union's) flattened; an optional's None left out."""
    out = set()
    for arg in typing.get_args(literal):
        if typing.get_origin(arg) is typing.Literal:
            out |= values(arg)
        elif arg is not type(None):
            out.add(arg)
    return out


def _strings(node: ast.AST) -> set[str]:
    return {n.value for n in ast.walk(node) if isinstance(n, ast.Constant) and isinstance(n.value, str)}


def assigned_strings(tree: ast.AST) -> list[tuple[int, str, str]]:
    """(line, field, value) for every string a module's code gives a typed field: ``x.field = …``
    (tuple assignments too) and ``FrameRecord(field=…)``; a RefineResult's ``skipped`` is a
    ``refine_skipped``."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign):
            for target in node.targets:
                pairs = [(target, node.value)]
                if isinstance(target, ast.Tuple) and isinstance(node.value, ast.Tuple):
                    pairs = list(zip(target.elts, node.value.elts, strict=True))
                for t, v in pairs:
                    if isinstance(t, ast.Attribute) and t.attr in TYPED:
                        found += [(node.lineno, t.attr, s) for s in _strings(v)]
        elif isinstance(node, ast.Call):
            name = getattr(node.func, "id", getattr(node.func, "attr", ""))
            for kw in node.keywords:
                if name == "FrameRecord" and kw.arg in TYPED:
                    found += [(node.lineno, kw.arg, s) for s in _strings(kw.value)]
                elif name == "RefineResult" and kw.arg == "skipped":
                    found += [(node.lineno, "refine_skipped", s) for s in _strings(kw.value)]
    return found


def test_the_checker_sees_attribute_tuple_and_keyword_assignments():
    code = (
        'r.refine_skipped = x or ("deadline" if y else "late")\n'
        'r.pose_from, r.placed_by = "fovea", "wide"\n'
        'FrameRecord(fovea_skipped="tired")\n'
        'RefineResult(skipped="too_small")\n'
    )
    got = {(f, v) for _, f, v in assigned_strings(ast.parse(code))}
    assert got == {
        ("refine_skipped", "deadline"),
        ("refine_skipped", "late"),
        ("pose_from", "fovea"),
        ("placed_by", "wide"),
        ("fovea_skipped", "tired"),
        ("refine_skipped", "too_small"),
    }


@pytest.mark.parametrize(
    "path", sorted(RUNTIME.rglob("*.py")), ids=lambda p: p.relative_to(RUNTIME).as_posix()
)
def test_the_runtime_gives_a_path_field_only_a_value_of_its_type(path):
    bad = [
        f"{path.relative_to(RUNTIME)}:{line}: {name} = {value!r}, expected one of {sorted(values(TYPED[name]))}"
        for line, name, value in assigned_strings(ast.parse(path.read_text()))
        if value not in values(TYPED[name])
    ]
    assert not bad, "\n".join(bad)


def test_the_service_counts_every_path_and_the_wire_carries_it():
    counters = {c.name for c in T.COUNTERS}
    assert {f"poses_from_{v}" for v in values(PoseFrom)} <= counters
    assert {f"refine_skipped_{v}" for v in values(RefineSkipped) - {""}} <= counters
    assert "fovea_skipped_deadline" in counters
    fields = P.PoseMessage.model_fields
    assert values(fields["pose_from"].annotation) == values(PoseFrom)
    assert values(fields["refine_start"].annotation) == values(RefineStart) - {""}
    assert values(fields["fovea_placed_by"].annotation) == values(PlacedBy) - {""}
    assert values(WideStatus) - {""} == values(P.PoseStatus) - {"rejected"}


def test_the_stages_are_telemetrys_and_the_wire_message_is_built_from_them():
    record = FrameRecord()
    assert list(record.times) == list(T.ESTIMATOR_STAGES) and not any(record.times.values())
    assert set(T.ESTIMATOR_STAGES) < set(T.STAGE_NAMES) and FOVEA_STAGES == T.ESTIMATOR_STAGES[3:6]
    record.times["refine"] = 0.0125
    assert record.times_ms()["refine"] == pytest.approx(12.5)
    assert list(P.StageTimes.model_fields) == [s.name for s in T.STAGES]
    for stage in T.STAGES:
        f = P.StageTimes.model_fields[stage.name]
        assert (f.annotation, f.default, f.description) == (float, 0.0, stage.meaning), stage.name
        assert f.json_schema_extra == {"unit": "ms"}
    times = P.StageTimes(session=3.5)
    assert times.model_dump() == {**dict.fromkeys(T.STAGE_NAMES, 0.0), "session": 3.5}
    with pytest.raises(ValueError):
        P.StageTimes(sesion=3.5)  # the wire's messages forbid unknown fields


def test_the_edge_score_is_evidence_only_where_the_refinement_sampled_the_silhouette():
    ran = FrameRecord(
        refine_start="fovea", refine_skipped="not_converged", refine_score=0.2, refine_points=80
    )
    assert ran.edge_score == 0.2
    for skipped in ("deadline", "too_small"):
        assert math.isnan(
            FrameRecord(refine_start="wide", refine_skipped=skipped, refine_points=80).edge_score
        )
    assert math.isnan(FrameRecord(refine_score=0.2, refine_points=80).edge_score)  # not run
