"""Safe files: atomic writes and loading that never runs code.

Everything nmhw saves (core states, deployed chips, checkpoints) is a tree of tensors and plain
values written with ``torch.save`` to a temporary file beside the target, flushed, fsynced and
renamed over it — a crash leaves the old file or the new one, never half of one. Loading takes
only torch's zip archives, with ``torch.load(weights_only=True)``, which refuses pickled code.
"""

from __future__ import annotations

import glob
import io
import os
import pickle
import tempfile
import zipfile
from pathlib import Path
from typing import Any, BinaryIO

import torch

from nmhw.errors import PickleRefused, StateError

# The umask is read once, at import: reading it means setting it, which would race with other
# threads creating files (the remote server saves core states from several worker threads).
_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` so that readers see either the old or the complete new file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp's 0600 would surprise whoever shares the file
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def remove_orphans(path: str | os.PathLike[str]) -> list[Path]:
    """Delete the temporary files that writes of ``path`` killed midway left beside it (see
    :func:`atomic_write_bytes`); returns them. Call it where no other writer of ``path`` runs,
    at the start of the program that owns the file."""
    path = Path(path)
    pattern = f".{glob.escape(path.name)}.*.tmp"
    orphans = sorted(p for p in path.parent.glob(pattern) if p.is_file() or p.is_symlink())
    for orphan in orphans:  # a directory of that name is not ours: left alone
        orphan.unlink(missing_ok=True)
    return orphans


def check_writable(
    path: str | os.PathLike[str], what: str = "the output file", example: str = "chip.pt"
) -> Path:
    """``path`` if :func:`atomic_write_bytes` could write it, checked before any work is done;
    else a one-line :class:`StateError` (a directory, a parent that is a file, no permission, a
    file system that refuses: a temporary file is made and removed in the nearest existing
    directory, since permission bits do not bind root)."""
    path = Path(path)
    if path.is_dir():
        raise StateError(f"{path} is a directory; give {what} a file name, e.g. {path / example}")
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    refused = f"cannot write {path}: {parent} is not a writable directory"
    if not parent.is_dir():
        raise StateError(refused)
    try:
        with tempfile.TemporaryFile(dir=parent, prefix=".nmhw-write-check-"):
            pass
    except OSError as exc:
        raise StateError(f"{refused} ({exc.strerror or exc})") from None
    return path


def save_state(obj: Any, path: str | os.PathLike[str]) -> Path:
    """Atomically save a tree of tensors and plain values."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return atomic_write_bytes(path, buffer.getvalue())


def _check_members(path: Path, fh: BinaryIO) -> None:
    """torch reads an archive's members without their checksums, so a flipped bit in a tensor
    would load as another weight: every member must be stored (as torch.save writes them; a
    compressed one could inflate without bound) and match its CRC-32."""
    damaged = f"{path}: a damaged nmhw state file"
    try:
        with zipfile.ZipFile(fh) as archive:
            packed = [
                i.filename for i in archive.infolist() if i.compress_type != zipfile.ZIP_STORED
            ]
            if packed:
                raise StateError(f"{path}: compressed members ({packed[0][:80]}), not torch.save's")
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, RuntimeError, ValueError) as exc:
        raise StateError(f"{damaged} ({exc})") from None  # RuntimeError: "encrypted"
    if bad is not None:
        raise StateError(
            f"{damaged} ({bad[:80]} fails its checksum); restore it from a copy (a file torch "
            "saved with torch.serialization.set_crc32_options(False) must be saved again with "
            "it on)"
        )


def load_state(path: str | os.PathLike[str]) -> Any:
    """Load what :func:`save_state` wrote, refusing anything that would execute code. The file
    is opened once, so a writer replacing the path meanwhile (a training run's checkpoint)
    cannot swap what was checked for what loads."""
    path = Path(path)
    if path.is_dir():
        raise StateError(f"{path}: a directory, not a state file")
    if not path.is_file():
        raise StateError(f"{path}: no such file")
    with path.open("rb") as fh:
        return _load_checked(path, fh)


def _load_checked(path: Path, fh: BinaryIO) -> Any:
    if os.fstat(fh.fileno()).st_size == 0:
        raise StateError(f"{path}: the file is empty")
    if not zipfile.is_zipfile(fh):  # save_state writes torch's zip archive; this is not one
        fh.seek(0)
        if fh.read(1) == b"\x80":  # a pickle's PROTO opcode
            raise PickleRefused(
                f"{path}: a plain pickle, not a torch.save archive; nmhw reads only tensors and "
                "plain values and never unpickles code"
            )
        raise StateError(f"{path}: not a readable nmhw state file (not a torch.save archive)")
    _check_members(path, fh)
    fh.seek(0)
    try:
        return torch.load(fh, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:  # torch's advice, weights_only=False, would run code
        raise PickleRefused(
            f"{path}: pickles objects other than tensors and plain values; nmhw never unpickles "
            "code"
        ) from None
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise StateError(f"{path}: not a readable nmhw state file ({first})") from None
