"""`moca3d status DIR`: an artifact's chain, whether each link is fresh, and whether its files are whole."""

from __future__ import annotations

from pathlib import Path

from ..artifacts import chain
from ..console import PlainTable, print_table

BAD_STATES = ("stale", "missing", "broken", "incomplete")


def run_status(directory: Path) -> bool:
    """Print the chain of `directory`; returns whether every link is fresh and whole."""
    rows = chain(Path(directory))
    table = PlainTable(title=f"moca3d status {directory}")
    for col in ("artifact", "kind", "role", "id", "state"):
        table.add_column(col)
    for r in rows:
        table.add_row("  " * r["depth"] + r["path"], r["kind"], r["role"] or "", r["id"].removeprefix("sha256:")[:12],
                      r["state"])
    print_table(table, whole=True)       # paths whole: a folded path cannot be copied or grepped
    return not any(r["state"].startswith(BAD_STATES) for r in rows)
