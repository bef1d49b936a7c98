"""Control characters from users' names never reach a terminal raw (issue 32): `text.printable`, the log, tables
and the one error line escape them; ordinary text (accents, CJK, the message's own lines) is kept as it is."""

import re

from moca3d_cli import console
from moca3d_cli.cli import main
from moca3d_cli.text import printable

RAW = re.compile("[\x00-\x09\x0b-\x1f\x7f-\x9f\u2028\u2029\u202a-\u202e\u2066-\u2069]")
EVIL = "x\033]0;PWNED\007\033[2Jy\u202egnp.jpg"


def test_printable_escapes_every_control_character_and_keeps_the_rest():
    assert printable(EVIL) == "x\\x1b]0;PWNED\\x07\\x1b[2Jy\\u202egnp.jpg"
    assert printable("café 日本語 a b.jpg") == "café 日本語 a b.jpg"
    assert printable("a\nb\x00\x7f\x85\u2028") == "a\\x0ab\\x00\\x7f\\x85\\u2028"
    every = "".join(map(chr, range(0x300))) + "\u2028\u2029\u202a\u202e\u2066\u2069"
    assert not RAW.search(printable(every).replace("\n", ""))


def test_log_and_tables_escape_names_and_keep_the_messages_own_lines(capsys):
    console.set_quiet(False)
    console.log(f"predicted {EVIL}\nnext line")
    table = console.PlainTable()
    table.add_column("name")
    table.add_row(EVIL)
    console.print_table(table)
    out = capsys.readouterr().out
    assert not RAW.search(out) and "PWNED\\x07" in out and "\nnext line" in out


def test_the_error_line_escapes_a_file_name(tmp_path, capsys):
    missing = tmp_path / EVIL
    assert main(["--quiet", "status", str(missing)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and not RAW.search(err.rstrip("\n")) and "PWNED\\x07" in err, err
