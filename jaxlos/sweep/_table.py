"""The results table on disk: ``results.npz`` (numpy columns) and ``results.csv``."""

from pathlib import Path

import numpy as np

from .. import _io

_ROWS_PER_BLOCK = 20_000


def _formats(table: dict) -> str:
    fmts = []
    for v in table.values():
        if v.dtype.kind in "US":
            fmts.append("%s")
        elif v.dtype == bool or v.dtype.kind in "iu":
            fmts.append("%d")
        else:
            fmts.append("%.9g")
    return ",".join(fmts) + "\n"


def _csv_blocks(table: dict):
    yield ",".join(table) + "\n"
    fmt = _formats(table)
    cols = list(table.values())
    n = len(cols[0]) if cols else 0
    for lo in range(0, n, _ROWS_PER_BLOCK):
        block = zip(*(c[lo : lo + _ROWS_PER_BLOCK].tolist() for c in cols))
        yield "".join(fmt % row for row in block)


def csv_text(table: dict) -> str:
    """The table as CSV: a header of column names, one line per variant."""
    return "".join(_csv_blocks(table))


def write_csv(path, table: dict):
    """Stream the CSV to a temporary file in blocks of rows, then rename it into place
    (a million-row table never sits in memory as text)."""
    with _io.atomic_file(path) as f:
        for text in _csv_blocks(table):
            f.write(text)


def write_table(out, table: dict):
    """``out/results.npz`` and ``out/results.csv``, each written atomically."""
    out = Path(out)
    _io.write_npz(out / "results.npz", **table)
    write_csv(out / "results.csv", table)


def read_table(path) -> dict:
    """A ``results.npz`` back as a dict of numpy columns."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files}
