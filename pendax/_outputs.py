"""Results folders that never lose work and never mix runs.

A folder is checked *before* any compute (it must be a creatable, writable folder, and empty
unless `force`); with `force` only what pendax wrote there before (listed in its manifest) is
removed. Every file is written under a temporary name in the same folder and renamed into
place, so a crash leaves no half-written file; each write is recorded in the manifest. A file
written over a whole run (`stream_records`) grows as `<stem>.partial.npy`, a valid file of the
rows so far at every moment (what a killed run leaves, and what a resumed one continues), in the
manifest meanwhile, so `--force` also clears it.
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import json
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from ._version import __version__

__all__ = [
    "MANIFEST", "prepare_folder", "write_atomic", "write_json", "stream_records", "partial_path",
    "run_metadata",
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
    file's folder). A `root` that no longer exists is an error (`FileNotFoundError`), never
    created again."""
    path = Path(path)
    if root is not None and not Path(root).is_dir():  # removed under a run: never recreate it
        raise FileNotFoundError(errno.ENOENT, "the results folder is gone", str(root))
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


def partial_path(path: str | os.PathLike) -> Path:
    """Where `stream_records` grows `path` while it is written: `<stem>.partial<suffix>`."""
    path = Path(path)
    return path.with_name(f"{path.stem}.partial{path.suffix}")


def _header_text(dtype: np.dtype, rows: int) -> bytes:
    d = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": (rows,)}
    return repr(d).encode("latin1")


def _npy_header(dtype: np.dtype, rows: int, size: int) -> bytes:
    """A `.npy` (format 1.0) header of `rows` records of `dtype`, padded to `size` bytes."""
    text = _header_text(dtype, rows)
    if len(text) + 11 > size:
        raise ValueError(f"npy header of {len(text)} bytes does not fit in {size}.")
    return b"\x93NUMPY\x01\x00" + (size - 10).to_bytes(2, "little") + text.ljust(size - 11) + b"\n"


@contextlib.contextmanager
def stream_records(
    path: str | os.PathLike, length: int, root=None, keep: int = 0
) -> Iterator[Callable[[np.ndarray], None]]:
    """Write the `.npy` file `path` of `length` records as they come, without holding them:
    yields `append(rows)` (1-d record arrays of one dtype, in order; the first fixes it).

    The rows go to `<stem>.partial.npy` beside it (listed in `root`'s manifest, default the
    file's folder), which is at every moment a valid `.npy` of the rows appended so far: each
    append is synced to disk before its header counts it, so a kill, a full disk or an error
    leaves the complete rows readable (`numpy.load`). When the block ends with all `length`
    rows, the file is renamed to `path`. `keep=k` continues a partial file after its first `k`
    rows (resuming after a kill; later rows are dropped).
    """
    path = Path(path)
    root = Path(root) if root is not None else path.parent
    part = partial_path(path)
    if keep and keep == length and path.exists() and not part.exists():
        yield lambda rows: None  # finished before: nothing to write
        return
    _record(root, part)
    done, dtype, offset = 0, None, 0
    with open(part, "r+b" if keep else "wb") as fh:
        if keep:
            try:
                np.lib.format.read_magic(fh)
                shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
            except (ValueError, OSError) as err:
                raise ValueError(f"{part}: not a partial record file ({err}).") from None
            offset = fh.tell()
            if shape[0] < keep:
                raise ValueError(f"{part}: holds {shape[0]} complete rows, fewer than {keep}.")
            fh.truncate(offset + keep * dtype.itemsize)
            fh.seek(0, os.SEEK_END)
            done = keep

        def append(rows: np.ndarray) -> None:
            nonlocal done, dtype, offset
            if dtype is None:
                dtype = rows.dtype
                # room for the header of all `length` rows, so it is rewritten in place
                offset = 64 * ((len(_header_text(dtype, length)) + 11) // 64 + 1)
                fh.write(_npy_header(dtype, 0, offset))
            if rows.dtype != dtype or done + len(rows) > length:
                raise ValueError(f"{path.name}: rows of {rows.dtype} after {done} rows of "
                                 f"{dtype}, of {length} in all.")  # fmt: skip
            fh.write(np.ascontiguousarray(rows).tobytes())
            fh.flush()
            os.fsync(fh.fileno())
            done += len(rows)
            fh.seek(0)
            fh.write(_npy_header(dtype, done, offset))
            fh.flush()
            os.fsync(fh.fileno())
            fh.seek(0, os.SEEK_END)

        yield append
    if done != length:
        raise RuntimeError(f"{path.name}: {done} of {length} rows written.")
    os.replace(part, path)
    _record(root, path)
    _unrecord(root, part)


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
