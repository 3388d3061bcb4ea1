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
import math
import os
import re
import stat
from importlib import resources
from typing import Any

import numpy as np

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


MAX_JSON_BYTES = 64 << 20
"""Largest JSON file read, checked with ``stat`` before reading (64 MiB).  The largest real one,
a lightstage-12288 device.json with every LED array inline, is 1.9 MB of text (indented).
Parsed, text takes up to 24 times its size as Python objects (8 for arrays of floats, 24 for
``[{}, {}, ...]``), so the worst file that passes needs about 1.5 GB."""

MAX_JSON_DEPTH = 64
"""Deepest nesting of arrays and objects accepted.  The tool's files nest
at most 8 levels (the schemas in ``schemas/``; a scan.json 7); Python's json module and the
validator above recurse once per level, and 100,000 levels end in RecursionError.  Checked
on the text, without recursion, before parsing."""

MAX_JSON_INT = 2**63 - 1
"""Largest integer magnitude accepted: no field of the tool's files needs more than 64 bits,
numpy conversions overflow beyond it, and Python refuses to parse ints of over 4300 digits
with a ValueError of its own."""

# A JSON string, its closing quote optional: an unterminated one runs to the end of the text, and
# the match never backtracks (with the quote required, 64 MB of '"\\' took quadratic time).
_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"?', re.DOTALL)
_NOT_A_BRACKET = bytes(b for b in range(256) if b not in b"[]{}")
_SURROGATE_ESCAPE = re.compile(rb"\\u[dD][89a-fA-F]")
_SURROGATE = re.compile("[\ud800-\udfff]")
_OTHER_BOMS = ((b"\x00\x00\xfe\xff", "UTF-32"), (b"\xff\xfe\x00\x00", "UTF-32"), (b"\xfe\xff", "UTF-16"),
               (b"\xff\xfe", "UTF-16"))


class _Refused:
    """Stands in, while parsing, for a value :func:`read_json` refuses; the walk afterwards names its place."""

    __slots__ = ("problem",)

    def __init__(self, problem: str):
        self.problem = problem


def _bracket_depth(data: bytes) -> int:
    """Deepest nesting of the brackets in ``data`` (all of them), counted in chunks with numpy, no recursion."""
    brackets = data.translate(None, _NOT_A_BRACKET)
    deepest, depth, step = 0, 0, 1 << 22
    for i in range(0, len(brackets), step):
        a = np.frombuffer(brackets, np.uint8, min(step, len(brackets) - i), i)
        run = depth + np.cumsum(np.where((a == 0x5B) | (a == 0x7B), 1, -1), dtype=np.int64)
        deepest, depth = max(deepest, int(run.max())), int(run[-1])
        if deepest > MAX_JSON_DEPTH:
            break
    return deepest


def _too_deep(data: bytes) -> bool:
    """True when JSON text ``data`` nests arrays and objects deeper than :data:`MAX_JSON_DEPTH`."""
    if _bracket_depth(data) <= MAX_JSON_DEPTH:  # brackets inside strings counted too: 0.5 s for 64 MB
        return False
    return _bracket_depth(_JSON_STRING.sub(b"", data)) > MAX_JSON_DEPTH  # strings rarely hold brackets


def _show(text: str, n: int = 40) -> str:
    """``text`` quoted as ASCII (surrogates escaped), cut at ``n`` characters."""
    return json.dumps(text[:n]) + ("..." if len(text) > n else "")


def _loads(text: str):
    """``(document, True if a _Refused stands in it)``: ``json.loads`` with hooks that mark what is refused."""
    marks = []

    def refuse(problem):
        marks.append(problem)
        return _Refused(problem)

    def obj(pairs):
        doc = dict(pairs)
        if len(doc) == len(pairs):
            return doc
        seen = set()
        return refuse(f"duplicate key {_show(next(k for k, _ in pairs if k in seen or seen.add(k)))}")

    def constant(name):
        return refuse(f"{name} is not a JSON number (non-finite numbers are refused)")

    def number(text):
        value = float(text)
        return value if math.isfinite(value) else refuse(f"number {text[:30]} is beyond the 64-bit float range")

    def integer(text):
        if len(text) <= 20 and abs(value := int(text)) <= MAX_JSON_INT:
            return value
        return refuse(f"integer {text[:30]}{'...' if len(text) > 30 else ''} is outside the 64-bit range")

    doc = json.loads(text, object_pairs_hook=obj, parse_constant=constant, parse_float=number, parse_int=integer)
    return doc, bool(marks)


def _first_refused(doc) -> tuple[str, str] | None:
    """``(JSON path, problem)`` of the first refused value or lone surrogate in ``doc`` (walked without recursion)."""
    stack = [(doc, "")]
    while stack:
        node, where = stack.pop()
        if isinstance(node, _Refused):
            return where, node.problem
        if isinstance(node, str) and _SURROGATE.search(node):
            return where, f"string {_show(node)} holds a lone UTF-16 surrogate escape"
        if isinstance(node, dict):
            for key in node:
                if _SURROGATE.search(key):
                    return where, f"key {_show(key)} holds a lone UTF-16 surrogate escape"
            stack.extend((v, f"{where}.{k}" if where else k) for k, v in reversed(node.items()))
        elif isinstance(node, list):
            stack.extend((v, f"{where}[{i}]") for i, v in reversed(list(enumerate(node))))
    return None


def _decode(data: bytes, path) -> str:
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]  # a UTF-8 byte-order mark (Windows editors write one): ignored, as RFC 8259 allows
    for bom, name in _OTHER_BOMS:
        if data.startswith(bom):
            raise InputError(f"{name} text (it starts with a {name} byte-order mark); save it as UTF-8", path)
    if b"\0" in data:
        raise InputError(f"holds a NUL byte at offset {data.index(0)}: binary or UTF-16 data, not UTF-8 JSON text",
                         path)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise InputError(f"not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start})", path) from None


def read_json(path, schema_name: str | None = None, max_bytes: int = MAX_JSON_BYTES) -> Any:
    """Read a JSON file the tool takes as input; every problem is an :class:`InputError` naming ``path``.

    The one loader of the tool's input files (scan.json, device.json, card.json,
    svbrdf.json, a resumed batch's report.json, training run files).  Refused: a
    path that is not a regular file, more than ``max_bytes`` (checked with ``stat``
    before reading), text that is not UTF-8 (a UTF-8 byte-order mark is skipped),
    nesting deeper than :data:`MAX_JSON_DEPTH`, malformed JSON, duplicate keys,
    ``NaN``/``Infinity``/``-Infinity`` and numbers beyond float64 (``1e400``),
    integers beyond 64 bits, strings with a lone surrogate escape (``"\\ud800"``),
    and, with ``schema_name``, anything ``schemas/<schema_name>.schema.json`` refuses.
    """
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            what = "a folder" if stat.S_ISDIR(st.st_mode) else "not a regular file"
            raise InputError(f"is {what}, expected a JSON file", path)
        if st.st_size > max_bytes:
            raise InputError(f"file is {st.st_size} bytes, larger than the {max_bytes} byte limit", path)
        with open(path, "rb") as f:
            # read what the stat promised (+1 to see growth): a small file must not cost a max_bytes buffer
            data = f.read(min(st.st_size, max_bytes) + 1)
            if len(data) > st.st_size:  # grew since the stat: read on up to the limit
                data += f.read(max_bytes + 1 - len(data))
    except OSError as e:
        raise InputError(f"cannot read file ({e.strerror or e})", path) from None
    if len(data) > max_bytes:  # grew since the stat
        raise InputError(f"file is larger than the {max_bytes} byte limit", path)
    text = _decode(data, path)
    if _too_deep(data):
        raise InputError(f"JSON nested deeper than {MAX_JSON_DEPTH} levels", path)
    try:
        doc, marked = _loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"malformed JSON at line {e.lineno} column {e.colno}: {e.msg}", path) from None
    except RecursionError:  # not reached after the depth check; kept so no input can end in it
        raise InputError(f"JSON nested deeper than {MAX_JSON_DEPTH} levels", path) from None
    if (marked or _SURROGATE_ESCAPE.search(data)) and (bad := _first_refused(doc)) is not None:
        raise InputError(f"{bad[0][:120] or '(top level)'}: {bad[1]}", path)
    if schema_name is not None:
        validate(doc, schema_name, path)
    return doc
