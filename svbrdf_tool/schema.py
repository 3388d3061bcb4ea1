"""A small JSON Schema (draft 2020-12 subset) validator for the files in ``schemas/``.

The runtime depends on no JSON Schema package, so this module checks the subset
of keywords our schemas use: ``type``, ``const``, ``enum``, ``required``,
``properties``, ``additionalProperties``, ``items``, ``minItems``, ``maxItems``,
``minimum``, ``maximum``, ``exclusiveMinimum``, ``exclusiveMaximum``,
``minLength``, ``maxLength``, ``pattern``, ``oneOf``, ``anyOf`` and local
``$ref``.  Errors name the offending field as a JSON path (``camera.K[1]``).
The test suite checks it against the ``jsonschema`` package on the same
documents.
"""

from __future__ import annotations

import functools
import json
import re
from importlib import resources
from typing import Any

from .errors import InputError

_TYPES = {
    "object": dict,
    "array": list,
    "string": str,
    "boolean": bool,
}


@functools.lru_cache(maxsize=None)
def load_schema(name: str) -> dict:
    """Return the schema ``schemas/<name>.schema.json`` shipped with the package."""
    text = resources.files("svbrdf_tool").joinpath("schemas", f"{name}.schema.json").read_text()
    return json.loads(text)


def _type_ok(value: Any, t: str) -> bool:
    if t == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if t == "integer":
        return (isinstance(value, int) and not isinstance(value, bool)) or (
            isinstance(value, float) and value.is_integer()
        )
    if t == "null":
        return value is None
    return isinstance(value, _TYPES[t])


def _json_equal(a: Any, b: Any) -> bool:
    """JSON equality as JSON Schema defines it: booleans are not the numbers 0 and 1."""
    if isinstance(a, bool) or isinstance(b, bool):
        return isinstance(a, bool) and isinstance(b, bool) and a == b
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_json_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_json_equal(a[k], b[k]) for k in a)
    return a == b


def _errors(value: Any, schema: dict, root: dict, path: str):
    if "$ref" in schema:
        ref = schema["$ref"]
        if not ref.startswith("#/"):
            raise ValueError(f"only local $ref supported, got {ref}")
        target = root
        for part in ref[2:].split("/"):
            target = target[part]
        yield from _errors(value, target, root, path)
        return
    where = path or "(top level)"
    if "type" in schema:
        types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        if not any(_type_ok(value, t) for t in types):
            yield f"{where}: expected {' or '.join(types)}, got {type(value).__name__}"
            return
    if "const" in schema and not _json_equal(value, schema["const"]):
        yield f"{where}: must be {json.dumps(schema['const'])}, got {json.dumps(value)[:60]}"
    if "enum" in schema and not any(_json_equal(value, e) for e in schema["enum"]):
        yield f"{where}: must be one of {', '.join(map(json.dumps, schema['enum']))}"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if value != value or value in (float("inf"), float("-inf")):
            yield f"{where}: must be a finite number"
        if "minimum" in schema and value < schema["minimum"]:
            yield f"{where}: must be >= {schema['minimum']}, got {value}"
        if "maximum" in schema and value > schema["maximum"]:
            yield f"{where}: must be <= {schema['maximum']}, got {value}"
        if "exclusiveMinimum" in schema and value <= schema["exclusiveMinimum"]:
            yield f"{where}: must be > {schema['exclusiveMinimum']}, got {value}"
        if "exclusiveMaximum" in schema and value >= schema["exclusiveMaximum"]:
            yield f"{where}: must be < {schema['exclusiveMaximum']}, got {value}"
    if isinstance(value, str):
        if "minLength" in schema and len(value) < schema["minLength"]:
            yield f"{where}: must have at least {schema['minLength']} characters"
        if "maxLength" in schema and len(value) > schema["maxLength"]:
            yield f"{where}: must have at most {schema['maxLength']} characters"
        if "pattern" in schema and not re.search(schema["pattern"], value):
            yield f"{where}: does not match {schema['pattern']}"
    if isinstance(value, list):
        if "minItems" in schema and len(value) < schema["minItems"]:
            yield f"{where}: needs at least {schema['minItems']} items, got {len(value)}"
        if "maxItems" in schema and len(value) > schema["maxItems"]:
            yield f"{where}: allows at most {schema['maxItems']} items, got {len(value)}"
            return  # refuse before walking a huge array
        if "items" in schema:
            for i, item in enumerate(value):
                yield from _errors(item, schema["items"], root, f"{path}[{i}]")
    if isinstance(value, dict):
        for key in schema.get("required", []):
            if key not in value:
                yield f"{where}: missing required field '{key}'" if path else f"missing required field '{key}'"
        props = schema.get("properties", {})
        for key, item in value.items():
            sub = f"{path}.{key}" if path else key
            if key in props:
                yield from _errors(item, props[key], root, sub)
            elif schema.get("additionalProperties") is False:
                yield f"{sub}: unknown field"
            elif isinstance(schema.get("additionalProperties"), dict):
                yield from _errors(item, schema["additionalProperties"], root, sub)
    for key in ("oneOf", "anyOf"):
        if key in schema:
            ok = [not list(_errors(value, s, root, path)) for s in schema[key]]
            if (key == "oneOf" and sum(ok) != 1) or (key == "anyOf" and not any(ok)):
                yield f"{where}: does not match any allowed form"


def validation_errors(document: Any, schema_name: str) -> list[str]:
    """All problems of ``document`` against ``schemas/<schema_name>.schema.json``."""
    schema = load_schema(schema_name)
    return list(_errors(document, schema, schema, ""))


def validate(document: Any, schema_name: str, path=None) -> None:
    """Raise :class:`InputError` naming the first problem (and ``path``) if invalid."""
    errs = validation_errors(document, schema_name)
    if errs:
        more = f" (and {len(errs) - 1} more)" if len(errs) > 1 else ""
        raise InputError(f"invalid {schema_name} file: {errs[0]}{more}", path)


def read_json(path, schema_name: str | None = None, max_bytes: int = 64 << 20) -> Any:
    """Read a JSON file, refusing files above ``max_bytes`` and malformed JSON."""
    import os

    try:
        size = os.path.getsize(path)
    except OSError as e:
        raise InputError(f"cannot read file ({e.strerror or e})", path) from None
    if size > max_bytes:
        raise InputError(f"file is {size} bytes, larger than the {max_bytes} byte limit", path)
    try:
        with open(path, "rb") as f:
            doc = json.loads(f.read().decode("utf-8"))
    except UnicodeDecodeError:
        raise InputError("not UTF-8 text", path) from None
    except json.JSONDecodeError as e:
        raise InputError(f"malformed JSON at line {e.lineno} column {e.colno}: {e.msg}", path) from None
    except OSError as e:
        raise InputError(f"cannot read file ({e.strerror or e})", path) from None
    if schema_name is not None:
        validate(doc, schema_name, path)
    return doc
