"""Names shared by the report's tables and figures: file-name slugs and the paper's severity levels."""

from __future__ import annotations

SLUG_KEEP = "-_."


def slug(*parts: str) -> str:
    """A file stem from `parts`: each part's characters outside [A-Za-z0-9-_.] become '-', joined by '_'."""
    return "_".join("".join(ch if ch.isalnum() or ch in SLUG_KEEP else "-" for ch in str(p)) for p in parts if p)


def paper_level(corruption: str) -> int | None:
    """The severity level that is the paper's setting of a registered corruption (None if unknown)."""
    try:
        from viobench.corruptions import get_corruption

        return int(get_corruption(corruption).paper_level)
    except (KeyError, ValueError, TypeError, ImportError):
        return None
