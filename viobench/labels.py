"""Names shared by the report's tables, figures and the leaderboard: file-name slugs, model labels (training seeds)
and the paper's severity levels."""

from __future__ import annotations

SLUG_KEEP = "-_."


def slug(*parts: str) -> str:
    """A file stem from `parts`: each part's characters outside [A-Za-z0-9-_.] become '-', joined by '_'."""
    return "_".join("".join(ch if ch.isalnum() or ch in SLUG_KEEP else "-" for ch in str(p)) for p in parts if p)


def train_seed_of(model: dict) -> int | None:
    """The training seed a record's model config names (`train_seed`, the ablation's runs), else None."""
    k = (model.get("config") or {}).get("train_seed")
    return None if k is None else int(k)


def model_label(model: dict) -> str:
    """How tables and the leaderboard name a record's model: its registered name, with `.seed<K>` for the
    weights of training seed K (so runs of different trainings are never averaged as one model's)."""
    k = train_seed_of(model)
    return model["name"] if k is None else f"{model['name']}.seed{k}"


def paper_level(corruption: str) -> int | None:
    """The level a cell of a registered corruption runs at without a severity: the paper's setting, or level 3
    (the default) for a corruption the paper does not have; None for a name not registered here."""
    try:
        from viobench.corruptions import get_corruption

        spec = get_corruption(corruption)
    except (KeyError, ImportError):
        return None
    return int(spec.paper_level) if spec.paper_level is not None else 3


def in_paper(corruption: str) -> bool:
    """Whether a registered corruption is one of the paper's (has a paper level)."""
    try:
        from viobench.corruptions import get_corruption

        return get_corruption(corruption).paper_level is not None
    except (KeyError, ImportError):
        return False
