"""Loading result records for the leaderboard, each validated against `leaderboard/schema.json` on load.

    load_sources(sources, skip_invalid=False) -> Loaded   records of results folders and entries folders
    validate_schema(obj, where)                           RecordError naming the file and the JSON path

A source is either a results folder (a folder with `records/`, as `viobench run` writes) or a folder of
record JSON files (`leaderboard/entries/`, the records the project publishes; a wheel ships them as one
archive, see `entries_archive`). Every file is checked twice: against the JSON Schema (draft 2020-12, with
`jsonschema` when installed) and by `viobench.results.validate` (the record reader's own rules). With
`skip_invalid` (what `viobench leaderboard` uses), a file that does not read, parse or validate is named in
`Loaded.problems` and the others load.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable

from viobench.leaderboard.entries_archive import entries_dir
from viobench.results import RecordError, ResultRecord

HERE = Path(__file__).resolve().parent
SCHEMA_PATH = HERE / "schema.json"
REFERENCE_DIR = HERE / "reference"


@lru_cache(maxsize=1)
def schema() -> dict[str, Any]:
    return json.loads(SCHEMA_PATH.read_text(encoding="utf-8"))


@lru_cache(maxsize=1)
def _validator():
    try:
        import jsonschema
    except ImportError:  # the reader's own checks still run
        return None
    cls = jsonschema.validators.validator_for(schema())
    cls.check_schema(schema())
    return cls(schema())


MAX_MESSAGE = 300  # characters of a value quoted in a message (a 5 MB field must not make a 5 MB message)


def clip(text: str, n: int = MAX_MESSAGE) -> str:
    """`text`, cut to `n` characters with a note of how much was left out."""
    return text if len(text) <= n else f"{text[:n]}... ({len(text) - n} more characters)"


def schema_message(e: Any) -> str:
    """A jsonschema error as one short line: sizes instead of a long value, the nearest alternative of a oneOf."""
    if e.validator in ("oneOf", "anyOf") and e.context:
        near = [c for c in e.context if c.validator != "type"] or list(e.context)
        e = near[0]
    inst, v = e.instance, e.validator_value
    if e.validator in ("maxLength", "minLength") and isinstance(inst, str):
        return f"{len(inst)} characters (expected {'at most' if e.validator == 'maxLength' else 'at least'} {v})"
    if e.validator in ("maxItems", "minItems") and isinstance(inst, list):
        return f"{len(inst)} items (expected {'at most' if e.validator == 'maxItems' else 'at least'} {v})"
    if e.validator == "pattern" and isinstance(inst, str):
        return f"{clip(repr(inst), 80)} does not match {v!r}"
    return clip(e.message)


def _path_text(path: Iterable[Any]) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "(top level)"


def validate_schema(obj: Any, where: str | Path | None = None) -> None:
    """RecordError unless `obj` matches `leaderboard/schema.json` (and `viobench.results.validate`)."""
    v = _validator()
    if v is not None:
        errors = sorted(v.iter_errors(obj), key=lambda e: (len(e.absolute_path), list(map(str, e.absolute_path))))
        if errors:
            e = errors[0]
            more = f" (and {len(errors) - 1} more schema error(s))" if len(errors) > 1 else ""
            raise RecordError(where, f"does not match leaderboard/schema.json at {_path_text(e.absolute_path)}: "
                                     f"{schema_message(e)}{more}")
    ResultRecord.from_dict(obj, where)


def read_validated(path: str | Path) -> ResultRecord:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise RecordError(p, f"cannot read ({e})") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise RecordError(p, f"not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    validate_schema(obj, p)
    return ResultRecord.from_dict(obj, p)


def record_files(source: str | Path) -> list[Path]:
    """The record JSON files of a results store (`<dir>/records/*.json`) or of an entries folder (`<dir>/*.json`)."""
    d = Path(source)
    if not d.is_dir():
        raise ValueError(f"{d}: not a folder (expected a results store or a folder of record JSON files)")
    sub = d / "records"
    folder = sub if sub.is_dir() else d
    return sorted(p for p in folder.glob("*.json") if not p.name.startswith("."))


@dataclass
class Loaded:
    records: list[ResultRecord] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)   # invalid files skipped, each named (skip_invalid)
    sources: list[str] = field(default_factory=list)
    duplicates: int = 0                                 # the same cell hash met again (the first one kept)


def load_sources(sources: Iterable[str | Path] | None = None, *, skip_invalid: bool = False) -> Loaded:
    """Records of every source (default: `leaderboard/entries/`); the first file of a cell hash wins.

    An invalid file raises RecordError naming it, unless `skip_invalid`: then it goes to `problems` (its name
    and what is wrong) and loading goes on."""
    out = Loaded()
    seen: set[str] = set()
    for src in (list(sources) if sources else [entries_dir()]):
        out.sources.append(str(src))
        for p in record_files(src):
            try:
                rec = read_validated(p)
            except Exception as e:  # noqa: BLE001 - e.g. JSON nested too deep: still one named problem
                err = e if isinstance(e, RecordError) else \
                    RecordError(p, f"cannot be read as a record ({type(e).__name__}: {e})")
                if not skip_invalid:
                    raise err from None
                out.problems.append(clip(str(err), 2 * MAX_MESSAGE))
                continue
            if rec.cell_hash in seen:
                out.duplicates += 1
                continue
            seen.add(rec.cell_hash)
            out.records.append(rec)
    return out


def is_submitted(rec: ResultRecord) -> bool:
    return (rec.model or {}).get("source") == "submitted" or (rec.status or {}).get("provenance") == "submitted"
