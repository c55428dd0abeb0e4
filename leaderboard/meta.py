"""A submission's metadata (meta.json): its schema, its limits and reading it.

    meta, problems = read_meta(path)        # meta is None unless it reads and matches META_SCHEMA

The field rules (name pattern, lengths, list sizes) live once, in `leaderboard/schema.json`'s
`$defs/submission` (a stored record's `model.submission` must meet them too); `META_SCHEMA` is that
definition for meta.json: the same fields less the ones viobench adds (`replaced`, `trajectory_sha256`),
all listed ones required as documented, unknown keys refused. See docs/SUBMITTING.md.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from viobench.leaderboard.records import schema, schema_message

# a method's name: starts with a letter or digit, then letters, digits, . _ + -; 64 characters at most.
# Matched whole with re.fullmatch (`$` in re.match also matches before a final newline: "my-vio\n").
NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9._+-]{0,63}"
NAME_RULE = "letters, digits and . _ + - (at most 64, starting with a letter or digit)"
MAX_META_BYTES = 1 << 20       # meta.json itself: 1 MiB
ADDED_BY_VIOBENCH = ("replaced", "trajectory_sha256")
REQUIRED = ["name", "authors", "description", "dataset", "corruption"]


def _meta_schema() -> dict[str, Any]:
    rec = schema()
    sub = rec["$defs"]["submission"]
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "viobench submission metadata (meta.json)",
        "type": "object",
        "required": REQUIRED,
        "additionalProperties": False,
        "properties": {k: v for k, v in sub["properties"].items() if k not in ADDED_BY_VIOBENCH},
        "$defs": rec["$defs"],
    }


META_SCHEMA: dict[str, Any] = _meta_schema()


def valid_name(name: Any) -> bool:
    """Whether `name` is a submission name (the whole string; a trailing newline is refused)."""
    return isinstance(name, str) and re.fullmatch(NAME_PATTERN, name) is not None


def same_authors(a: Any, b: Any) -> bool:
    """Whether two author lists name the same people in the same order (whitespace runs count as one space)."""
    def norm(x: Any) -> list[str] | None:
        return [" ".join(str(s).split()) for s in x] if isinstance(x, list) else None
    return norm(a) is not None and norm(a) == norm(b)


def schema_problems(obj: Any, where: str) -> list[str]:
    """Every way `obj` fails META_SCHEMA, one short message each naming `where` and the field."""
    try:
        import jsonschema
    except ImportError:  # a minimal check of the required keys
        if not isinstance(obj, dict):
            return [f"{where}: expected a JSON object"]
        return [f"{where}: missing {k!r}" for k in REQUIRED if k not in obj]
    v = jsonschema.Draft202012Validator(META_SCHEMA)
    out = []
    for e in sorted(v.iter_errors(obj), key=lambda e: list(map(str, e.absolute_path))):
        at = "/".join(map(str, e.absolute_path)) or "(top level)"
        msg = schema_message(e)
        if at == "name" and e.validator in ("pattern", "oneOf"):
            msg += f"; expected {NAME_RULE}"
        out.append(f"{where}: {at}: {msg}")
    return out


def read_meta(path: str | Path) -> tuple[dict[str, Any] | None, list[str]]:
    """The metadata of `path` and [] when it is valid; otherwise None and every problem."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > MAX_META_BYTES:
            return None, [f"{p}: {size} bytes (expected at most {MAX_META_BYTES}; see the limits in "
                          "docs/SUBMITTING.md)"]
        obj = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None, [f"{p}: file not found (the submission's metadata, see docs/SUBMITTING.md)"]
    except (OSError, UnicodeDecodeError) as e:
        return None, [f"{p}: cannot read ({e})"]
    except json.JSONDecodeError as e:
        return None, [f"{p}, line {e.lineno}: not valid JSON (column {e.colno}: {e.msg})"]
    except RecursionError:
        return None, [f"{p}: not valid JSON (nested too deep)"]
    problems = schema_problems(obj, str(p))
    return (obj if not problems else None), problems
