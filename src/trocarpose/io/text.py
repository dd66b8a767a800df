"""Reading the small text files users hand us (CSV tables, exported from a spreadsheet or an
acquisition script) with one-line errors."""

from __future__ import annotations

from pathlib import Path

from ..errors import TrocarposeError


def read_csv_text(path: str | Path) -> str:
    """The text of a CSV file, without a leading byte-order mark (Excel's "CSV UTF-8" writes one,
    and it would otherwise become part of the first header).  A missing file, a folder or a file
    that is not UTF-8 text raises TrocarposeError naming it."""
    path = Path(path)
    if not path.exists():
        raise TrocarposeError(f"{path}: file not found")
    if path.is_dir():
        raise TrocarposeError(f"{path}: is a folder, expected a CSV file")
    try:
        return path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise TrocarposeError(f"{path}: not UTF-8 text (byte {exc.start}); save it as a UTF-8 CSV file") from None
