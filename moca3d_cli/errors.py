"""Errors a user can cause. The CLI prints them as one line and exits 1; tracebacks only with --debug."""


class MocaError(Exception):
    """A user-facing failure: the message names the file/field and what to do."""


def where(path, record=None, field=None) -> str:
    """`path[: record][ field]` — the prefix every user-facing message starts with."""
    out = str(path)
    if record is not None:
        out += f": {record}"
    if field is not None:
        out += f" field '{field}'"
    return out
