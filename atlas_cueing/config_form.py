"""The operator console's config form, from the config model's JSON schema; and the
difference between two revisions.

:func:`form_fields` walks the JSON schema of :class:`atlas_cueing.config.PlatformConfig`
together with the current values and returns one field per editable leaf: its dotted
path (``cueing.tilt.gain``; the elements of a fixed-length vector each get one:
``cueing.rotational.gain.0``), a label with its unit, the input kind and the schema's
bounds. The browser only renders them; the server validates (the same pydantic models and
the machine envelope as every write). Pure: no I/O.
"""

from __future__ import annotations

import re
from typing import Any

#: A unit from the last part(s) of a field name, longest first (the config's naming
#: convention: ``rate_limit_deg_s``, ``hp_wn_rad_s``, ``position_m``, ``control_hz``).
NAME_UNITS: tuple[tuple[str, str], ...] = (
    ("_rad_s3", "rad/s³"), ("_rad_s2", "rad/s²"), ("_rad_s", "rad/s"), ("_deg_s", "deg/s"), ("_m_s3", "m/s³"),
    ("_m_s2", "m/s²"), ("_m_s", "m/s"), ("_deg", "deg"), ("_kt", "kt"), ("_ms", "ms"), ("_hz", "Hz"),
    ("_bytes", "bytes"), ("_m", "m"), ("_s", "s"),
)
AXES = "xyz"
_BRACKET = re.compile(r"\[([^\]]+)\]")


def unit_of(name: str, description: str = "") -> str:
    """The unit of a field: the first ``[...]`` of its description, else its name's
    suffix; "" when it has neither."""
    m = _BRACKET.search(description or "")
    if m:
        return m.group(1).strip()
    for suffix, unit in NAME_UNITS:
        if name.endswith(suffix):
            return unit
    return ""


def _resolve(schema: dict, node: dict) -> dict:
    seen = 0
    while "$ref" in node:
        seen += 1
        if seen > 32:
            raise ValueError(f"schema reference loop at {node['$ref']}")
        ref = node["$ref"]
        if not ref.startswith("#/$defs/"):
            raise ValueError(f"unsupported schema reference {ref!r}")
        node = {**schema["$defs"][ref.removeprefix("#/$defs/")], **{k: v for k, v in node.items() if k != "$ref"}}
    return node


def _non_null(schema: dict, node: dict) -> tuple[dict, bool]:
    """(the schema without its ``null`` alternative, whether null is allowed)."""
    node = _resolve(schema, node)
    alts = node.get("anyOf")
    if not alts:
        return node, node.get("type") == "null"
    rest = [a for a in alts if _resolve(schema, a).get("type") != "null"]
    nullable = len(rest) < len(alts)
    if len(rest) == 1:
        extra = {k: v for k, v in node.items() if k not in ("anyOf", "default")}
        return {**_resolve(schema, rest[0]), **extra}, nullable
    return node, nullable


def _bounds(node: dict) -> dict[str, float]:
    return {k: node[k] for k in ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum") if k in node}


def form_fields(schema: dict, values: dict, live_sections: tuple[str, ...] = (),
                skip: tuple[str, ...] = ("platform_id",)) -> list[dict[str, Any]]:
    """One dict per editable leaf, in schema order:

    ``path`` (dotted), ``section``, ``label`` (with ``[unit]`` when it has one), ``unit``,
    ``kind`` (``number``, ``integer``, ``text``, ``select``, ``bool``, ``list`` (strings,
    comma separated) or ``json`` (anything else, a list of numbers of no fixed length
    included, edited as JSON)), ``value``, ``nullable``,
    ``options`` (select), the schema's bounds, ``help`` (its description) and ``live``
    (its section applies to a running pipeline; else at the next restart)."""
    out: list[dict[str, Any]] = []

    def leaf(path: list[str], node: dict, value: Any, kind: str, nullable: bool, **extra: Any) -> None:
        name = path[-1] if not path[-1].isdigit() else path[-2]
        unit = unit_of(name, node.get("description", ""))
        if not unit and kind in ("number", "integer"):
            unit = "1"  # a plain number: a gain, a damping ratio, a count
        label = ".".join(path[1:]) if len(path) > 1 else path[0]
        if path[-1].isdigit():
            k = int(path[-1])
            label = ".".join(path[1:-1]) + (f" {AXES[k]}" if extra.pop("axes", False) else f" [{k}]")
        out.append({"path": ".".join(path), "section": path[0], "label": label + (f" [{unit}]" if unit else ""),
                    "unit": unit, "kind": kind, "value": value, "nullable": nullable,
                    "live": path[0] in live_sections, "help": node.get("description", ""), **_bounds(node),
                    **extra})

    def walk(path: list[str], node: dict, value: Any) -> None:
        node, nullable = _non_null(schema, node)
        typ = node.get("type")
        if typ == "object" and "properties" in node and isinstance(value, dict):
            for name, sub in node["properties"].items():
                if not path and name in skip:
                    continue
                walk([*path, name], sub, value.get(name))
            return
        if "enum" in node:
            leaf(path, node, value, "select", nullable, options=list(node["enum"]))
        elif typ in ("number", "integer"):
            leaf(path, node, value, typ, nullable)
        elif typ == "boolean":
            leaf(path, node, value, "bool", nullable)
        elif typ == "string":
            leaf(path, node, value, "text", nullable, **({"pattern": node["pattern"]} if "pattern" in node else {}))
        elif typ == "array" and isinstance(value, list):
            items = _resolve(schema, node.get("items", {}))
            fixed = node.get("minItems") is not None and node.get("minItems") == node.get("maxItems")
            if items.get("type") in ("number", "integer") and not fixed:
                leaf(path, node, value, "json", nullable)  # a list of any length (e.g. CPUs): as JSON
            elif items.get("type") in ("number", "integer"):
                axes = node.get("minItems") == node.get("maxItems") == 3
                for k, v in enumerate(value):
                    elem = {**items, "description": node.get("description", "")}
                    leaf([*path, str(k)], elem, v, items["type"], False, axes=axes)
            elif items.get("type") == "string":
                leaf(path, node, value, "list", nullable)
            else:
                leaf(path, node, value, "json", nullable)
        else:
            leaf(path, node, value, "json", nullable)

    walk([], schema, values)
    return out


def config_diff(old: Any, new: Any, path: str = "") -> list[dict[str, Any]]:
    """What differs between two configs (JSON data): one ``{"path", "old", "new"}`` per
    changed leaf (lists of numbers compare element by element when their lengths agree)."""
    if isinstance(old, dict) and isinstance(new, dict):
        out: list[dict[str, Any]] = []
        for k in list(old) + [k for k in new if k not in old]:
            sub = f"{path}.{k}" if path else str(k)
            if k not in old:
                out.append({"path": sub, "old": None, "new": new[k]})
            elif k not in new:
                out.append({"path": sub, "old": old[k], "new": None})
            else:
                out += config_diff(old[k], new[k], sub)
        return out
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new) and not any(
            isinstance(x, dict | list) for x in old + new):
        return [{"path": f"{path}.{k}", "old": a, "new": b} for k, (a, b) in enumerate(zip(old, new, strict=True))
                if a != b]
    if old != new:
        return [{"path": path, "old": old, "new": new}]
    return []
