"""A `pendax sweep` results folder that survives a kill: its settings, its checkpoint, and
resuming it.

While a sweep runs, its folder holds `samples.partial.npy` (the complete samples so far, a
valid `.npy` at every moment: `pendax._outputs.stream_records`), `.sweep-resume.json` (what
defines the samples: the options that change a number, the resolved uncertainty, and the
sources and library versions that computed them) and `.sweep-checkpoint.pkl` (the running
`SweepStats` after the last complete chunk, compressed, written atomically). `--resume` checks the settings
against the command's, cuts the partial file back to the checkpoint's samples and continues:
a sample's numbers never depend on the chunking, so the end is the uninterrupted sweep's.
When the sweep ends, `samples.npy` and `summary.json` are written and the two resume files
removed.
"""

from __future__ import annotations

import json
import pickle
import shlex
import zlib
from pathlib import Path

import jax
import numpy as np
from jax.experimental import multihost_utils

from ._cache import _environment
from ._outputs import _manifest, _unrecord, partial_path, prepare_folder, write_atomic
from ._sweep_stats import SweepStats

__all__ = ["RESUME", "CHECKPOINT", "start", "resume", "save_checkpoint", "finish", "share",
           "write_failed"]  # fmt: skip

RESUME = ".sweep-resume.json"
CHECKPOINT = ".sweep-checkpoint.pkl"


def start(out: str | Path, force: bool, settings: dict, command: str) -> Path:
    """Prepare `out` for a new sweep (`prepare_folder`) and write its settings."""
    out = Path(out)
    if not force and (out / RESUME).exists():
        raise ValueError(
            f"--out {out}: holds an unfinished sweep; continue it with --resume (and the same "
            "options), or pass --force to start over."
        )
    prepare_folder(out, force)
    body = {"settings": settings, "environment": _environment(), "command": command}
    write_atomic(out / RESUME, lambda tmp: tmp.write_text(json.dumps(body, indent=2)), out)
    return out


def resume(out: str | Path, settings: dict) -> SweepStats | None:
    """The checkpoint of the unfinished sweep in `out` (None if it had finished no chunk),
    after checking that it was run with `settings` by these sources and library versions."""
    out = Path(out)
    if not (out / RESUME).is_file():
        done = (out / "summary.json").is_file()
        raise ValueError(
            f"--resume {out}: "
            + (
                "the sweep there is complete; nothing to resume."
                if done
                else f"no unfinished sweep there (no {RESUME})."
            )  # fmt: skip
        )
    saved = json.loads((out / RESUME).read_text())
    for k in sorted(set(settings) | set(saved["settings"])):
        theirs, mine = saved["settings"].get(k), _jsonable(settings.get(k))
        if theirs != mine:
            raise ValueError(
                f"--resume {out}: the sweep there has {k} = {_show(theirs)}, this command "
                f"{_show(mine)}; resume it with its own options ({saved['command']})."
            )
    if saved["environment"] != _environment():
        raise ValueError(
            f"--resume {out}: the sweep there was run by other pendax sources or library "
            "versions, whose numbers may differ; start it over with --force."
        )
    if not (out / CHECKPOINT).is_file():
        return None
    try:
        return pickle.loads(zlib.decompress((out / CHECKPOINT).read_bytes()))
    except (zlib.error, pickle.UnpicklingError, EOFError, AttributeError) as err:
        raise ValueError(f"--resume {out}: its checkpoint {CHECKPOINT} is unreadable ({err}); "
                         "start over with --force.") from None  # fmt: skip


def save_checkpoint(out: Path, stats: SweepStats) -> None:
    """Write the running `stats` atomically (after the chunk's rows are on disk)."""
    blob = zlib.compress(pickle.dumps(stats, protocol=pickle.HIGHEST_PROTOCOL), 1)
    write_atomic(out / CHECKPOINT, lambda tmp: tmp.write_bytes(blob), out)


def finish(out: Path) -> None:
    """Remove the resume files of a sweep whose results are all written."""
    for name in (CHECKPOINT, RESUME):
        (out / name).unlink(missing_ok=True)
        if name in _manifest(out):
            _unrecord(out, out / name)


def share(obj, lead: bool):
    """`obj` of process 0 on every process of a `jax.distributed` run (pickled, broadcast)."""
    if jax.process_count() == 1:
        return obj
    blob = np.frombuffer(pickle.dumps(obj), np.uint8) if lead else None
    size = multihost_utils.broadcast_one_to_all(np.int64(len(blob) if lead else 0))
    buf = blob if lead else np.zeros(int(size), np.uint8)
    return pickle.loads(np.asarray(multihost_utils.broadcast_one_to_all(buf)).tobytes())


def write_failed(err: OSError, out: Path, argv: list[str]) -> str:
    """The one-line error of a sweep whose results could not be written."""
    where = err.filename or out
    if not out.is_dir():
        return f"writing {where}: {err.strerror}; the results folder {out} is gone."
    part = partial_path(out / "samples.npy")
    try:
        held = int(np.load(part, mmap_mode="r").shape[0])
    except (OSError, ValueError):
        held = 0
    again = shlex.join(["pendax", *(a for a in argv if a not in ("--force", "--resume")),
                        "--resume"])  # fmt: skip
    return (
        f"writing {where}: {err.strerror}. The {held} complete samples are in "
        f"{part} (numpy.load reads it); once there is room, continue "
        f"with: {again}"
    )


def _jsonable(x):
    return json.loads(json.dumps(x))


def _show(x) -> str:
    text = json.dumps(x)
    return text if len(text) <= 80 else text[:77] + "..."
