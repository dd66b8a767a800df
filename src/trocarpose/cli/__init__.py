"""The one ``trocarpose`` command.

Each pipeline package contributes its subcommands through a ``cli`` module exposing
``register(subparsers)``; a subcommand stores its handler with
``parser.set_defaults(func=handler)``, where ``handler(args) -> int``.  Handlers import
heavy dependencies lazily so that ``trocarpose --help`` stays fast.

Errors the user can fix (bad files, wrong sizes, unknown ids) are raised as
:class:`trocarpose.errors.TrocarposeError` and printed as one line, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

from ..errors import CLI_RUNNING, PROGRESS_OFF, SIGTERM_SEEN, Terminated, TrocarposeError, to_devnull

# Order is the order of `trocarpose --help`.
SUBCOMMAND_MODULES = [
    "trocarpose.synth.cli",  # synth
    "trocarpose.detect.cli",  # train detector / train pose / export / predict
    "trocarpose.evaluate.cli",  # eval / compare
    "trocarpose.track.cli",  # track / demo / bench
    "trocarpose.markers.cli",  # markers ...
    "trocarpose.annotate.cli",  # calibrate / board-pose / annotate
]


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = argparse.ArgumentParser(
        prog="trocarpose",
        description="Where are the trocars? 5-DoF trocar pose estimation, tracking, "
        "marker-based localisation and dataset tools.",
    )
    parser.add_argument("--version", action="version", version=f"trocarpose {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # that part of the package is not built yet
                continue
            raise
        module.register(sub)
    return parser


# Options that name a file or folder a command writes.  They are checked before any work, so a
# typo does not cost an evaluation's or a rendering's minutes before it is reported.
OUTPUT_OPTIONS = ("out", "report", "contact_sheet", "plot", "overlay", "cache_dir")


# Options and positionals that name a file or folder a command reads.  No output may be one of
# them: `track in.mp4 --out in.mp4` used to replace the video with two lines of JSON and exit 0.
INPUT_OPTIONS = ("source", "images", "images_dir", "dataset", "rundir", "a", "b", "camera", "layout", "models",
                 "data", "val", "checkpoint", "detector", "backgrounds", "cad", "keypoints", "model", "sessions",
                 "reference", "calibrate", "estimate", "truth", "em", "transform", "target", "from_camera")


def _image_suffixes() -> frozenset[str]:
    from ..io.frames import IMAGE_SUFFIXES

    return frozenset(x.lower() for x in IMAGE_SUFFIXES)


def _media_suffixes() -> frozenset[str]:
    from ..io.frames import VIDEO_SUFFIXES

    return _image_suffixes() | frozenset(x.lower() for x in VIDEO_SUFFIXES)


def _paths(v) -> list[Path]:
    items = v if isinstance(v, (list, tuple)) else [v]
    return [Path(x) for x in items if isinstance(x, (str, os.PathLike)) and str(x) not in ("", "-")]


def check_outputs_are_not_inputs(args) -> None:
    """One-line error when an output path is an input's, or two outputs are the same path."""
    from ..io.frames import split_bag_spec

    inputs = {}
    for name in INPUT_OPTIONS:
        for p in _paths(getattr(args, name, None)):
            # BAG:TOPIC (a source, a --camera's CameraInfo, a --truth pose topic) reads the bag:
            # `--out rec.bag` replaced the recording with the results and exited 0
            p = Path(split_bag_spec(str(p))[0])
            if p.exists():
                inputs.setdefault(p.resolve(), "--" + name.replace("_", "-") if name not in
                                  ("source", "images", "images_dir", "dataset", "rundir", "a", "b") else name.upper())
    seen: dict[Path, str] = {}
    for name in OUTPUT_OPTIONS:
        for p in _paths(getattr(args, name, None)):
            r, flag = p.resolve(), "--" + name.replace("_", "-")
            if r in inputs:
                raise TrocarposeError(f"{flag} {p}: is also the input {inputs[r]}; writing there would destroy it")
            # an input folder is read file by file (its images, and a frame folder's
            # timestamps.csv): one of those named as an output would be replaced (predict wrote its
            # JSON over a photo and exited 0).  Only the folder's own files: nothing below is read.
            if (r.is_file() and r.parent in inputs and name not in getattr(args, "outputs_not_read", ())
                    and (r.suffix.lower() in _image_suffixes() or r.name.lower() == "timestamps.csv")):
                raise TrocarposeError(f"{flag} {p}: is a file of the input folder {inputs[r.parent]} ({r.parent}); "
                                      "writing there would destroy it")
            # a JSON/CSV output over an existing photo or video (not an input, but somebody's)
            if (name == "out" and r.is_file() and r.suffix.lower() in _media_suffixes()
                    and not getattr(args, "out_writes_media", False)):
                raise TrocarposeError(f"{flag} {p}: is an existing image or video; this command writes its results "
                                      "as text there, which would destroy it")
            if r in seen:
                raise TrocarposeError(f"{flag} {p}: is also {seen[r]}'s path; give each output its own")
            seen[r] = flag


def one_line(exc: BaseException) -> str:
    """A TrocarposeError's message, also when a DataLoader worker raised it: PyTorch re-raises it in
    the main process with the worker's whole traceback in the message; its last line is ours."""
    text = str(exc)
    if "Original Traceback" in text:
        last = text.strip().splitlines()[-1]
        text = last.split("TrocarposeError: ", 1)[-1]
    return text


def _file_blocking(path) -> Path | None:
    """The nearest existing ancestor of ``path`` if it is a file (nothing can be written below it)."""
    p = Path(path)
    a = next((q for q in p.parents if q.exists()), None)
    return a if a is not None and not a.is_dir() else None


def check_output_paths(args) -> None:
    """One-line errors for output paths that cannot be written: below a file, or in a folder
    without write permission."""
    for name in OUTPUT_OPTIONS:
        v = getattr(args, name, None)
        flag = "--" + name.replace("_", "-")
        if isinstance(v, str) and not v.strip():  # `--overlay ""` from a script's empty variable
            raise TrocarposeError(f"{flag}: empty path")
        if not isinstance(v, (str, os.PathLike)) or str(v) == "-":
            continue
        p = Path(v)
        if name == "out" and getattr(args, "out_is_folder", False) and p.exists() and not p.is_dir():
            # before the work: eval found this out only after every image, and lost the figures
            raise TrocarposeError(f"{flag} {p}: exists and is not a folder (this command writes a folder there)")
        if p.exists():
            continue  # the command decides about an existing output (overwrite, refuse, resume)
        blocker = _file_blocking(p)
        if blocker is not None:
            raise TrocarposeError(f"{flag} {p}: cannot write there, {blocker} is a file")
        a = next((q for q in p.parents if q.exists()), None)
        if a is not None and not os.access(a, os.W_OK):
            raise TrocarposeError(f"{flag} {p}: cannot write in {a} (permission denied)")



def _importing(frame) -> bool:
    """Whether the interrupted code is inside an ``import`` (a frame of importlib's bootstrap)."""
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        frame = frame.f_back
    return False


def _defer_if_importing(frame, handler) -> bool:
    """Libraries guard their optional imports with `except BaseException` (trimesh does): a stop
    raised inside an import is swallowed and the command runs on (or fails with an ImportError).
    So inside one, ``handler`` tries again in 50 ms rather than now; True when deferred."""
    import signal

    if _importing(frame) and hasattr(signal, "setitimer"):
        signal.signal(signal.SIGALRM, handler)
        signal.setitimer(signal.ITIMER_REAL, 0.05)
        return True
    return False


def _on_sigterm(signum, frame):
    """SIGTERM, and SIGHUP (the terminal or SSH session closed): stop as Ctrl-C does, keeping what
    was done (the stream's end message, a playable overlay)."""
    import signal

    SIGTERM_SEEN["seen"] = True
    if _defer_if_importing(frame, _on_sigterm):
        return
    # One stop is enough: a second SIGTERM while the command saves what it did (eval's outputs,
    # a checkpoint) would break that off and lose it.  SIGKILL still ends a stuck process.
    signal.signal(signal.SIGTERM, _seen_again)
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, _seen_again)
    raise Terminated()


def _on_sighup(signum, frame):
    """The terminal or SSH session closed: what was printed to it now fails (EIO), so the
    terminal's descriptors go to /dev/null first; then stop as for SIGTERM."""
    import os
    import stat

    for fd in (1, 2):
        try:  # a terminal is a character device (isatty itself can fail once it has hung up)
            if stat.S_ISCHR(os.fstat(fd).st_mode):
                to_devnull(fd)
        except OSError:
            pass
    _on_sigterm(signum, frame)


def _on_sigint(signum, frame):
    """Ctrl-C, as Python's own handler, but never inside an import (see :func:`_defer_if_importing`)."""
    if _defer_if_importing(frame, _on_sigint):
        return
    raise KeyboardInterrupt


def _seen_again(signum, frame):
    SIGTERM_SEEN["seen"] = True


def main(argv: list[str] | None = None) -> int:
    """Run one ``trocarpose`` command line; returns its exit status (2: an error; 130: Ctrl-C;
    143: SIGTERM, which stops the work as Ctrl-C does, keeping what was done)."""
    import signal
    import threading

    previous = {}
    if threading.current_thread() is threading.main_thread():  # only there can Python take signals
        previous[signal.SIGTERM] = signal.signal(signal.SIGTERM, _on_sigterm)
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:  # not one a caller set
            previous[signal.SIGINT] = signal.signal(signal.SIGINT, _on_sigint)
        if hasattr(signal, "SIGHUP") and signal.getsignal(signal.SIGHUP) is signal.SIG_DFL:  # not nohup's
            previous[signal.SIGHUP] = signal.signal(signal.SIGHUP, _on_sighup)
        if hasattr(signal, "SIGALRM"):  # the deferral's timer handler, put back too
            previous[signal.SIGALRM] = signal.getsignal(signal.SIGALRM)
    SIGTERM_SEEN["seen"] = False
    # FFmpeg's own log lines ("moov atom not found") beside the one-line error that names the video;
    # read when OpenCV opens its first video, so set before any (a value the user set is kept)
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    CLI_RUNNING["depth"] += 1  # notes to the terminal, beside the progress bars
    progress_before = PROGRESS_OFF["off"]  # a command run inside another keeps the outer one's choice
    try:
        rc = _main(argv)
        # commands that keep their work on Ctrl-C return 130 themselves; a SIGTERM stopped them
        return 143 if rc == 130 and SIGTERM_SEEN["seen"] else rc
    finally:
        CLI_RUNNING["depth"] -= 1
        PROGRESS_OFF["off"] = progress_before  # a library call after the command draws its bars again
        if previous and hasattr(signal, "setitimer"):
            signal.setitimer(signal.ITIMER_REAL, 0)  # no deferred stop left to fire later
        for signum, handler in previous.items():
            if argv is None and signum == signal.SIGINT:
                # the command line's own process (console script, python -m): it exits right after
                # this, its work complete; a Ctrl-C in that exit killed it without a word (status -2)
                signal.signal(signum, signal.SIG_IGN)
                continue
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)


def _stopped(command: str | None, exc: KeyboardInterrupt) -> int:
    """The one line and exit status of a command stopped by Ctrl-C or SIGTERM."""
    term = isinstance(exc, Terminated)
    print(f"trocarpose{' ' + command if command else ''}: {'terminated' if term else 'interrupted'}", file=sys.stderr)
    return 143 if term else 130


def _main(argv: list[str] | None) -> int:
    try:  # Ctrl-C while the subcommands' modules are imported: the same one line as during the work
        parser = build_parser()
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse's own errors (exit 2) and --help (0): returned, as every other outcome
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2
    except KeyboardInterrupt as exc:
        return _stopped(None, exc)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    PROGRESS_OFF["off"] = PROGRESS_OFF["off"] or bool(getattr(args, "no_progress", False))
    try:
        check_output_paths(args)
        check_outputs_are_not_inputs(args)
        return int(args.func(args) or 0)
    except TrocarposeError as exc:
        print(f"trocarpose {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:  # a missing or unwritable path (e.g. --out inside a file): name it, no traceback
        where = f": {exc.filename}" if exc.filename else ""
        blocker = _file_blocking(exc.filename) if exc.filename else None
        why = f"cannot write there, {blocker} is a file" if blocker else (exc.strerror or str(exc))
        print(f"trocarpose {args.command}: error: {why}{where if not blocker else ''}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        return _stopped(args.command, exc)
