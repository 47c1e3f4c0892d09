"""Make the generated OpenAPI document say what the service really does (checked by schemathesis).

FastAPI's generator gets four things wrong for this service, fixed here after generation:

- error responses: every 4xx/5xx body is an RFC 9457 problem (`application/problem+json`, schema
  `Problem`), including the 422 FastAPI adds for request validation (it documents its own
  `HTTPValidationError` as `application/json`, which the service never sends);
- optional query and form fields come out as `anyOf: [T, null]`, but a query string or a form field
  cannot carry a JSON null: absent is the only way to leave them out, so they are documented as `T`;
- `POST /detect`'s `image` part is PNG, JPEG or BMP, and `calibration` is JSON: documented as the
  multipart encoding's content types, not `application/octet-stream`;
- the `epc` path parameter gets the pattern of the spellings it takes (24 hex digits or an EPC URN).
"""

from __future__ import annotations

from typing import Any

from app.service.problems import PROBLEM_MEDIA_TYPE

# The spellings' shape; a URN's field values (company prefix length, serial range) are checked by
# app.epc and refused with 422 `invalid-epc`, which a regular expression cannot say.
EPC_PATTERN = r"^([0-9A-Fa-f]{24}|[Uu][Rr][Nn]:[Ee][Pp][Cc]:[0-9A-Za-z.:-]+)$"
PROBLEM_REF = {"$ref": "#/components/schemas/Problem"}
IMAGE_TYPES = "image/png, image/jpeg, image/bmp"


def _not_nullable(schema: dict[str, Any]) -> dict[str, Any]:
    options = schema.get("anyOf")
    if not isinstance(options, list):
        return schema
    kept = [o for o in options if o != {"type": "null"}]
    if len(kept) != 1 or len(kept) == len(options):
        return schema
    out = {k: v for k, v in schema.items() if k != "anyOf"}
    out.update(kept[0])
    return out


def tidy_openapi(schema: dict[str, Any]) -> dict[str, Any]:
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    multipart_refs: set[str] = set()
    for path, ops in schema.get("paths", {}).items():
        for op in ops.values():
            if not isinstance(op, dict):
                continue
            for status, response in op.get("responses", {}).items():
                if str(status)[0] in "45":
                    response["content"] = {PROBLEM_MEDIA_TYPE: {"schema": dict(PROBLEM_REF)}}
            for param in op.get("parameters", []):
                param["schema"] = _not_nullable(param.get("schema", {}))
                if param.get("in") == "path" and param.get("name") == "epc":
                    param["schema"]["pattern"] = EPC_PATTERN
            body = op.get("requestBody", {}).get("content", {}).get("multipart/form-data")
            if body is not None:
                ref = body.get("schema", {}).get("$ref", "")
                multipart_refs.add(ref.rsplit("/", 1)[-1])
                if path == "/detect":
                    body["encoding"] = {
                        "image": {"contentType": IMAGE_TYPES},
                        "calibration": {"contentType": "application/json"},
                    }
    for name in multipart_refs:
        model = components.get(name)
        if not model:
            continue
        props = model.get("properties", {})
        for key, prop in list(props.items()):
            prop = _not_nullable(prop)
            if prop.get("format") == "binary":
                prop.pop("contentMediaType", None)  # the part's type is in the encoding above
            props[key] = prop
    text = repr(schema.get("paths", {}))
    for unused in ("HTTPValidationError", "ValidationError"):
        if f"#/components/schemas/{unused}" not in text:
            components.pop(unused, None)
    return schema
