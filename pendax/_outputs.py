"""Results folders that never lose work and never mix runs.

A folder is checked *before* any compute (it must be a creatable, writable folder, and empty
unless `force`); with `force` only what pendax wrote there before (listed in its manifest) is
removed. Every file is written under a temporary name in the same folder and renamed into
place, so a crash leaves no half-written file; each write is recorded in the manifest. A file
written over a whole run (`stream_records`) has its temporary name in the manifest meanwhile, so
`--force` also clears what a killed run left.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from ._version import __version__

__all__ = [
    "MANIFEST", "prepare_folder", "write_atomic", "write_json", "stream_records", "run_metadata",
]  # fmt: skip

MANIFEST = ".pendax-files.json"
"""The file, in a results folder, listing (relative paths) what pendax wrote there."""


def _manifest(folder: Path) -> list[str]:
    try:
        return list(json.loads((folder / MANIFEST).read_text()))
    except (OSError, ValueError):
        return []


def prepare_folder(folder: str | os.PathLike, force: bool = False, option: str = "--out") -> Path:
    """Create `folder` (and parents) and check that pendax can write there, before any compute.

    A folder that already holds anything is refused unless `force`; with `force`, the files of
    its manifest (what pendax wrote there) are removed, anything else is left alone. Raises
    `ValueError` (one line, naming `option`) for a path that is a file, cannot be created or is
    not writable.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{option} {folder}: exists and is not a folder.")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".pendax-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise ValueError(f"{option} {folder}: cannot write there ({err.strerror}).") from None
    held = sorted(p.name for p in folder.iterdir())
    if held and not force:
        shown = ", ".join(held[:5]) + (", ..." if len(held) > 5 else "")
        raise ValueError(
            f"{option} {folder}: not empty ({shown}); choose a new folder, or pass --force to "
            "replace the results pendax wrote there."
        )
    if held:
        for rel in _manifest(folder):
            target = folder / rel
            if target.is_file():
                target.unlink()
        for sub in sorted((p for p in folder.rglob("*") if p.is_dir()), reverse=True):
            if not any(sub.iterdir()):
                sub.rmdir()
        (folder / MANIFEST).unlink(missing_ok=True)
    return folder


def _record(root: Path, path: Path) -> None:
    names = _manifest(root)
    rel = str(path.relative_to(root))
    if rel not in names:
        names.append(rel)
        tmp = root / f".{MANIFEST}.tmp{os.getpid()}"
        tmp.write_text(json.dumps(names, indent=0))
        os.replace(tmp, root / MANIFEST)


def write_atomic(path: str | os.PathLike, writer: Callable[[Path], object], root=None) -> Path:
    """Write `path` through `writer(tmp_path)` (a temporary name with the same suffix, in the
    same folder), then rename it into place; record it in `root`'s manifest (default: the
    file's folder)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        writer(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    _record(Path(root) if root is not None else path.parent, path)
    return path


def _unrecord(root: Path, path: Path) -> None:
    names = _manifest(root)
    rel = str(path.relative_to(root))
    if rel in names:
        names.remove(rel)
        tmp = root / f".{MANIFEST}.tmp{os.getpid()}"
        tmp.write_text(json.dumps(names, indent=0))
        os.replace(tmp, root / MANIFEST)


@contextlib.contextmanager
def stream_records(
    path: str | os.PathLike, length: int, root=None
) -> Iterator[Callable[[np.ndarray], None]]:
    """Write the `.npy` file `path` of `length` records as they come, without holding them:
    yields `append(rows)` (arrays of one dtype, in order; the first fixes the dtype), which
    appends to a temporary name listed in `root`'s manifest meanwhile (default: the file's
    folder). When the block ends with all `length` rows written the file is renamed into place
    and recorded; if it raises, or fewer rows came, the temporary file is removed."""
    path = Path(path)
    root = Path(root) if root is not None else path.parent
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    _record(root, tmp)
    done, dtype = 0, None
    try:
        with open(tmp, "wb") as fh:

            def append(rows: np.ndarray) -> None:
                nonlocal done, dtype
                if dtype is None:
                    dtype = rows.dtype
                    header = {"descr": np.lib.format.dtype_to_descr(dtype),
                              "fortran_order": False, "shape": (length, *rows.shape[1:])}  # fmt: skip
                    np.lib.format.write_array_header_1_0(fh, header)
                if rows.dtype != dtype or done + len(rows) > length:
                    raise ValueError(f"{path.name}: rows of {rows.dtype} after {done} rows of "
                                     f"{dtype}, of {length} in all.")  # fmt: skip
                fh.write(np.ascontiguousarray(rows).tobytes())
                done += len(rows)

            yield append
        if done != length:
            raise RuntimeError(f"{path.name}: {done} of {length} rows written.")
        os.replace(tmp, path)
        _record(root, path)
    finally:
        tmp.unlink(missing_ok=True)
        _unrecord(root, tmp)


def write_json(path: str | os.PathLike, obj, root=None) -> Path:
    """`obj` as indented JSON, atomically (`write_atomic`)."""
    text = json.dumps(obj, indent=2)
    return write_atomic(path, lambda tmp: tmp.write_text(text), root)


def _commit() -> str | None:
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
            timeout=5,
        )  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def run_metadata(units: dict[str, str], command: str | None = None) -> dict:
    """What produced a results file: pendax version and commit, the `command` line (default
    this process's), a UTC timestamp, and the `units` of its quantities."""
    return {
        "pendax_version": __version__,
        "pendax_commit": _commit(),
        "command": command or " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "timestamp_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "units": units,
    }
