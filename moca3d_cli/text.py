"""Text from users' files shown safely: control characters escaped before they reach a terminal or a file.

A file named `x\\033]0;PWNED\\007\\033[2Jy.jpg` printed raw retitles and clears the user's terminal, and a
`compare --label` with ESC/BEL would carry the same bytes into compare.md, .tex and .csv. Every name, path or
label from outside that the CLI prints or writes into a report goes through `printable`, which writes each
control character (C0, DEL, C1, line/paragraph separators and the bidirectional overrides that reorder what
a reader sees) as a visible Python-style escape, and leaves every other character, accents and CJK included,
as it is.
"""

from __future__ import annotations

import re

# Cc (C0, DEL, C1), U+2028/U+2029 (line/paragraph separators) and the bidi embeddings, overrides and isolates.
_UNSAFE = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029\u202a-\u202e\u2066-\u2069]")


def _escape(match: re.Match) -> str:
    code = ord(match.group())
    return f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}"


def printable(text) -> str:
    """`text` (any value, as str) with every control character escaped (`\\x1b`, `\\u202e`); fast when clean."""
    text = str(text)
    return text if text.isprintable() else _UNSAFE.sub(_escape, text)
