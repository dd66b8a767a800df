"""Deterministic JSON for dataset files: the same content always gives the same bytes.

BOP files key images by integer ids written as strings; they are written in numeric order
(``"2"`` before ``"10"``, as the BOP toolkit does), every other mapping with sorted keys, floats
with Python's shortest round-trip repr.  One top-level entry per line keeps diffs readable.
"""

from __future__ import annotations

import json
import os
import re
import stat
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import TrocarposeError


def to_jsonable(value: Any) -> Any:
    """numpy arrays/scalars -> lists/python numbers, recursively; dict keys -> str."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, float) and not np.isfinite(value):
        raise ValueError(f"cannot write a non-finite number ({value}) to JSON")
    return value


def json_number(v: Any, nd: int) -> float | None:
    """A number rounded to ``nd`` decimals for a JSON record, or None (JSON null) where there is
    no finite one (None, NaN, inf, or not a number at all): strict JSON has no NaN."""
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return round(v, nd) if np.isfinite(v) else None


def _key_order(k: str):
    return (0, int(k), "") if k.lstrip("-").isdigit() else (1, 0, k)


def dumps(content: Any) -> str:
    """Deterministic text of ``content``: top-level entries one per line, compact inside."""
    content = to_jsonable(content)

    def enc(v):
        return json.dumps(_sorted(v), separators=(", ", ": "), allow_nan=False)

    if isinstance(content, dict):
        items = [f"  {json.dumps(k)}: {enc(content[k])}" for k in sorted(content, key=_key_order)]
        return "{\n" + ",\n".join(items) + "\n}\n" if items else "{}\n"
    if isinstance(content, list):
        items = [f"  {enc(v)}" for v in content]
        return "[\n" + ",\n".join(items) + "\n]\n" if items else "[]\n"
    return enc(content) + "\n"


def _sorted(v):
    if isinstance(v, dict):
        return {k: _sorted(v[k]) for k in sorted(v, key=_key_order)}
    if isinstance(v, list):
        return [_sorted(x) for x in v]
    return v


def _inherited_fd(path: str) -> int | None:
    """The descriptor a path names, for ``/dev/stdout``, ``/dev/stderr``, ``/dev/fd/N`` and
    ``/proc/self/fd/N`` (as given, before any link is followed), else None."""
    path = os.path.normpath(path)  # //dev/stdout, /dev/../dev/stdout
    if path.startswith("//"):
        path = path[1:]
    if path in ("/dev/stdout", "/dev/stderr"):
        return 1 if path.endswith("stdout") else 2
    m = re.fullmatch(r"/(?:dev/fd|proc/self/fd)/(\d+)", path)
    return int(m.group(1)) if m else None


def _same_as_std(st: os.stat_result) -> int | None:
    """1 or 2 when ``st`` is the file this process's stdout or stderr is (the same device and
    inode), else None."""
    for fd in (1, 2):
        try:
            sd = os.fstat(fd)
        except OSError:
            continue
        if (st.st_dev, st.st_ino) == (sd.st_dev, sd.st_ino):
            return fd
    return None


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` so that no reader sees half a file: a temporary file beside it,
    renamed over it.

    Not so for a path that is not a regular file (``/dev/null``, a named pipe): renaming over it
    would replace the device itself with a file (run as root, ``--out /dev/null`` broke every other
    program's /dev/null), so it is written as a stream.  ``/dev/stdout`` and the like are written
    through the descriptor they name, which keeps a ``>> log`` redirect's earlier content.  A
    symbolic link is kept (the file it points to is replaced); one whose target's folder is missing
    (an unmounted share) is an error rather than a folder made on the wrong disk."""
    path = Path(path)
    try:
        st = os.stat(path)  # follows a link
    except (FileNotFoundError, NotADirectoryError):
        st = None
    fd = _inherited_fd(os.fspath(path))
    if fd is None and st is not None:  # a link to /dev/stdout, or a relative spelling: the same file as fd 1 or 2
        fd = _same_as_std(st)
    if fd is not None:
        stream = sys.stdout if fd == 1 else sys.stderr if fd == 2 else None
        if fd in (1, 2) and (stream is None or stream.closed):
            # started with it closed: fd 1 may now be any file this process opened
            raise TrocarposeError(f"{path}: cannot write (standard {'output' if fd == 1 else 'error'} is closed)")
        try:
            if stream is not None:
                stream.flush()  # what Python printed before comes first
            data = text.encode()
            while data:
                data = data[os.write(fd, data):]
        except OSError as exc:  # closed, read-only, or a pipe whose reader left
            raise TrocarposeError(f"{path}: cannot write ({exc.strerror or exc})") from None
        return
    if st is not None and stat.S_ISDIR(st.st_mode):
        raise TrocarposeError(f"{path}: is a folder, expected a file name")
    if st is not None and not stat.S_ISREG(st.st_mode):
        with open(path, "w") as f:
            f.write(text)
        return
    if path.is_symlink():
        target = Path(os.path.realpath(path))
        if st is None and not target.parent.is_dir():
            raise TrocarposeError(f"{path}: broken symbolic link (to {os.readlink(path)}): its folder does not exist")
        path = target
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def save_json(path: str | os.PathLike, content: Any) -> None:
    """Write ``content`` deterministically, atomically (:func:`write_text_atomic`)."""
    write_text_atomic(path, dumps(content))


def load_json(path: str | os.PathLike, what: str = "JSON file") -> Any:
    """Read a JSON file; a missing or malformed file raises a one-line TrocarposeError naming it."""
    path = Path(path)
    if not path.is_file():
        raise TrocarposeError(f"{path}: {what} not found")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise TrocarposeError(f"{path}: invalid JSON ({exc.msg} at line {exc.lineno})") from None
    except UnicodeDecodeError:
        raise TrocarposeError(f"{path}: not a text file") from None
