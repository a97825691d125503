"""The one writer of an ONNX artifact's metadata (``flightpose.*`` metadata_props).

Every step that records something in an artifact after its export — the fovea settings, the eval
summary, the no-target rule, the covariance calibration, the refinement's mesh — goes through
``set_metadata``: it replaces (or adds) one ``flightpose.<field>`` JSON document and validates the
whole set with the runtime's own reader (``flightpose.estimate.artifact.ArtifactMetadata.from_props``) before
the file is written, so a step can neither leave an artifact the runtime refuses nor silently do
nothing. ``copy_metadata`` carries the documents from one artifact to another (INT8 from FP32).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def _props(model) -> dict[str, str]:
    return {p.key: p.value for p in model.metadata_props}


def _write(model, props: dict[str, str], path: str | Path) -> None:
    import onnx

    from flightpose.estimate.artifact import ArtifactMetadata

    ArtifactMetadata.from_props(props, source=str(path))  # the runtime reads it, or this raises
    del model.metadata_props[:]
    for key, value in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, str(path))


def set_metadata(model_path: str | Path, field: str, doc: Any) -> None:
    """Write (or replace) ``flightpose.<field>`` = ``doc`` (JSON) in the artifact at ``model_path``."""
    import onnx

    from flightpose.estimate.artifact import PREFIX

    model = onnx.load(str(model_path))
    props = _props(model)
    props[PREFIX + field] = json.dumps(doc, sort_keys=True)
    _write(model, props, model_path)


def get_metadata(model_path: str | Path, field: str) -> Any:
    """The JSON document ``flightpose.<field>`` of an artifact (None when absent)."""
    import onnx

    from flightpose.estimate.artifact import PREFIX

    value = _props(onnx.load(str(model_path), load_external_data=False)).get(PREFIX + field)
    return None if value is None else json.loads(value)


def copy_metadata(src: str | Path, dst: str | Path) -> None:
    """Give ``dst`` exactly the metadata documents of ``src`` (validated as ``set_metadata`` does)."""
    import onnx

    props = _props(onnx.load(str(src), load_external_data=False))
    _write(onnx.load(str(dst)), props, dst)
