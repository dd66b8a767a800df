"""The training commands' resume rule: an option left out of ``train ... --resume`` keeps the
run's own value, one typed is followed and said (:func:`settle_resumed`, :func:`changed_lines`)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..errors import TrocarposeError

# What a setting changed on --resume does to the run, for the trainers' warnings
RESUME_EFFECTS = {
    "threads": "floating-point sums run in another order: not bitwise the same run",
    "device": "floating-point sums run in another order: not bitwise the same run",
    "epochs": "the rest of the cosine schedule is stretched over the new total: a warm restart, not one run of "
              "that length",
    "seed": "the sampling and augmentation draw other numbers",
}


class _LeftOut:
    """Marks a parser default: the value of an option the command did not type."""


_LEFT_OUT: dict[type, type] = {}


def left_out(value):
    """``value`` (an int, float or str) as a parser default that :func:`settle_resumed` can tell
    from the same value typed (argparse does not say which options were given)."""
    base = type(value)
    cls = _LEFT_OUT.setdefault(base, type(f"LeftOut{base.__name__.title()}", (_LeftOut, base), {}))
    return cls(value)


def was_typed(value) -> bool:
    """Whether an option's parsed value was typed on the command line (not None nor its
    :func:`left_out` default)."""
    return value is not None and not isinstance(value, _LeftOut)


def settle_resumed(args, recorded: dict | None, options, what: str, tied: dict | None = None) -> set[str]:
    """Fill each training option the command left out from the run it resumes, so that
    ``--resume`` alone continues the run as it was (a stage that changes a setting types it).

    ``args``: the parsed command, changed in place; an option is left out where its value is None
    or its :func:`left_out` default.  ``recorded``: the run's settings by name (its last
    session's), or None for a new run or a checkpoint too old to say.  ``options``: (name, flag)
    pairs.  ``tied``: name -> the option it belongs to, kept only where that one is kept too (a
    --val-split is the old --val's, not a newly typed one's).  Every marked default is made a plain
    value (checkpoints load with ``weights_only=True``, which refuses foreign classes).  Says on
    one line the settings taken from the run that differ from this command's defaults; returns
    the names of all taken from it.
    """
    kept, said = set(), []
    for name, flag in options:
        v = getattr(args, name, None)
        r = recorded.get(name) if recorded else None
        tie = (tied or {}).get(name)
        # (a --val typed again as the run had it keeps its --val-split too)
        tie_held = tie is None or tie in kept or _same_paths(getattr(args, tie, None), (recorded or {}).get(tie))
        if not was_typed(v) and r is not None and r != [] and tie_held:
            setattr(args, name, list(r) if isinstance(r, list) else r)
            kept.add(name)
            if r != v:
                said.append(" ".join(f"{flag} {x}" for x in r) if isinstance(r, list) else f"{flag} {r}")
    for name, v in vars(args).items():
        if isinstance(v, _LeftOut):
            setattr(args, name, type(v).__mro__[2](v))
    if said:
        print(f"{what}: resuming with the run's own {', '.join(said)} (left out of this command)", file=sys.stderr)
    return kept


def _same_paths(a, b) -> bool:
    """Whether two lists of folders name the same ones (as typed vs as a run recorded them, resolved)."""
    if not (isinstance(a, list) and isinstance(b, list)) or not a:
        return False
    return [str(Path(x).resolve()) for x in a] == [str(Path(x).resolve()) for x in b]


def check_kept(args, kept: set[str]) -> None:
    """Errors about settings :func:`settle_resumed` took from the run, which the command never
    named: a validation folder since moved, a CUDA device on a machine without one."""
    if "val" in kept:
        gone = [v for v in args.val if not Path(v).is_dir()]
        if gone:
            raise TrocarposeError(f"--val {gone[0]}: folder not found (the run's own, kept by --resume); give "
                                  "--val DIR, or --no-val to validate on a hold-out of --data")
    if "detector" in kept and args.detector and not Path(args.detector).is_dir():
        raise TrocarposeError(f"--detector {args.detector}: folder not found (the run's own, kept by --resume); "
                              "give --detector MODELDIR")
    if "device" in kept and args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise TrocarposeError("--device cuda (the run's own, kept by --resume): no CUDA device available to "
                                  "PyTorch here; give --device cpu")


def no_record_note(what: str, where, kept: list[str] | tuple = ()) -> None:
    """Say that a resumed run's own settings are unknown (a checkpoint from before they were kept
    in it, and no readable config.json): the options left out take their defaults, but for
    ``kept``, the flags its network's own config still records."""
    but = f" (but for {', '.join(kept)}, which its network's config records)" if kept else ""
    print(f"{what}: {where} is missing or unreadable and the checkpoint predates its own record of the "
          f"settings: the options left out of this command take their defaults, not the run's{but}", file=sys.stderr)


def read_run_config(path: Path) -> dict | None:
    """A run's config.json, or None where it is missing or unreadable."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) else None


def changed_lines(before: dict, now: dict, options) -> list[str]:
    """"FLAG NOW (the run so far: BEFORE)[: what that does]" for each (name, flag) of ``options``
    whose value ``now`` differs from ``before``, the last session's (a name it lacks is no change)."""
    out = []
    for key, flag in options:
        if key in before and before.get(key) != now.get(key):
            why = RESUME_EFFECTS.get(key)
            out.append(f"{flag} {now.get(key)} (the run so far: {before.get(key)})" + (f": {why}" if why else ""))
    return out
