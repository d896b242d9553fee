"""Validate payloads against the JSON Schemas in ``docs/schema/`` (tests and client tools; needs jsonschema)."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "docs" / "schema"
SCHEMA_FILES = {"tree": "tree.json", "trees": "trees.json", "pose": "pose.json", "status": "status.json", "error": "error.json"}


@lru_cache(maxsize=1)
def _registry():
    from referencing import Registry, Resource

    resources = []
    for filename in SCHEMA_FILES.values():
        contents = json.loads((SCHEMA_DIR / filename).read_text())
        resources.append((contents["$id"], Resource.from_contents(contents)))
    return Registry().with_resources(resources)


def validate_payload(payload: dict, kind: str) -> None:
    """Raise ``jsonschema.ValidationError`` unless ``payload`` matches the schema ``kind`` (tree, trees, pose, status, error)."""
    from jsonschema import Draft202012Validator

    schema = json.loads((SCHEMA_DIR / SCHEMA_FILES[kind]).read_text())
    Draft202012Validator(schema, registry=_registry()).validate(payload)
