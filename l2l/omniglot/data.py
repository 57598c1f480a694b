"""Omniglot (Lake et al. 2015): find, verify, download, preprocess once, cache.

The raw data is the standard pair ``images_background.zip`` / ``images_evaluation.zip`` (or the
folders they extract to). ``--data-dir`` or else ``$NMHW_DATA_DIR`` names a folder that holds
them, or the parent of an ``omniglot/`` folder that does (``shared/data`` and
``shared/data/omniglot`` both work); a named folder without them is an error, never silently
replaced by a cache. With no folder named they are looked for in the user cache
``$NMHW_CACHE_DIR`` (default ``~/.cache/nmhw``) ``/omniglot``, and downloaded there from the
official repository when missing. Every zip is checked against known digests before it is read,
and the files used are logged (``omniglot_sources``).

Preprocessing follows the authors' code (SPEC §3a): images in [0, 1], **not** inverted (stroke
0, background 1), bilinear resize 105 → 28, by one of :data:`RESIZES`. The result — all 1,623
characters × 20 drawers as 28 × 28 uint8 — is saved once per resize as a tensor file in the cache
directory (never in the repository), named after the resize and a digest of the source files it
was made from (their sha256, or for extracted folders the PNGs' names, sizes and times), so other
source files never reuse it. Only when no source is named or found does the newest cache file of
that resize stand in for them, and the log says so.
"""

from __future__ import annotations

import hashlib
import io
import os
import urllib.request
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from nmhw.errors import ConfigError, NmhwError, StateError
from nmhw.io import atomic_write_bytes, load_state, save_state
from nmhw.logs import get_logger

log = get_logger(__name__)

IMAGE_SIZE = 28
DRAWERS = 20
ZIP_NAMES = ("images_background", "images_evaluation")
OFFICIAL_URL = "https://raw.githubusercontent.com/brendenlake/omniglot/master/python/{name}.zip"
CACHE_FORMAT = "l2l.omniglot/1"
RESIZES = ("pil-bilinear", "tf-bilinear")
"""How a 105 × 105 PNG becomes 28 × 28. ``pil-bilinear``: PIL's bilinear filter, whose support
widens with the 3.75× reduction (antialiased; the project's own models were trained on it).
``tf-bilinear``: ``tf.image.resize``'s default, interpolating the four nearest pixels at
half-pixel centres with no antialiasing — what the authors' code feeds its network."""
Resize = Literal["pil-bilinear", "tf-bilinear"]
DATA_DIR_HELP = (
    "the folder holding images_background.zip and images_evaluation.zip (or their extracted "
    "folders), or its parent with an omniglot/ subfolder (default: $NMHW_DATA_DIR, else the "
    "user cache, downloading into it)"
)
"""What every command's ``--data-dir`` says (the accepted folders, as ``search_dirs`` has them)."""

KNOWN_DIGESTS: dict[str, dict[str, frozenset[str]]] = {
    # sha256 of the re-packed zips in the project's shared data folder (same PNGs, new container);
    # md5 of the official zips, as published (their sha256 is not known here).
    "images_background": {
        "sha256": frozenset({"512b4a2b61ff1c7d09db743d05d12aedc2a5f38192fa40d63fd91f0fc1504c88"}),
        "md5": frozenset({"68d2efa1b9178cc56df9314c21c6e718"}),
    },
    "images_evaluation": {
        "sha256": frozenset({"98893e98e6c7ac15783039de81205741dffe6bb4ac1e1f0c5568f6889e7e523c"}),
        "md5": frozenset({"6b91aef0f799c5bb55b94e3f2daec811"}),
    },
}


class DataNotFoundError(NmhwError, FileNotFoundError):
    """The Omniglot data is neither in the searched folders nor downloadable."""


class ChecksumError(NmhwError):
    """A zip's digest matches no known copy of Omniglot."""


@dataclass(frozen=True)
class Omniglot:
    """All characters, preprocessed: ``images`` (characters, 20, 28, 28) uint8 (255 = 1.0)."""

    images: torch.Tensor
    alphabets: tuple[str, ...]
    characters: tuple[str, ...]
    background: torch.Tensor
    """bool per character: True for the 30 background alphabets (964 characters)."""

    def __len__(self) -> int:
        return self.images.shape[0]


def cache_dir() -> Path:
    """``$NMHW_CACHE_DIR``, else ``$XDG_CACHE_HOME/nmhw``, else ``~/.cache/nmhw``."""
    if env := os.environ.get("NMHW_CACHE_DIR"):
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "nmhw"


def search_dirs(data_dir: str | os.PathLike[str] | None = None) -> list[Path]:
    """Where raw Omniglot is looked for, in order: the named folder (``data_dir``, else
    ``$NMHW_DATA_DIR``) and its ``omniglot/`` subfolder, or the cache's ``omniglot/``."""
    named = data_dir if data_dir is not None else os.environ.get("NMHW_DATA_DIR") or None
    if named is not None:
        return [Path(named), Path(named) / "omniglot"]
    return [cache_dir() / "omniglot"]


def _named_folder(data_dir: str | os.PathLike[str] | None) -> str | None:
    """How the user named the data folder (for messages), or None."""
    if data_dir is not None:
        return f"--data-dir {data_dir}"
    if env := os.environ.get("NMHW_DATA_DIR"):
        return f"NMHW_DATA_DIR={env}"
    return None


def file_digest(path: Path, algorithm: str) -> str:
    h = hashlib.new(algorithm)
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def verify_zip(path: Path, name: str) -> None:
    """Accept ``path`` only if its sha256 or md5 is a known digest of Omniglot's ``name`` zip."""
    known = KNOWN_DIGESTS[name]
    for algorithm, digests in known.items():
        if file_digest(path, algorithm) in digests:
            return
    raise ChecksumError(
        f"{path}: checksum matches no known {name}.zip (sha256 {file_digest(path, 'sha256')}); "
        "delete it and let it download again, or point --data-dir at a good copy"
    )


def _fetch(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=60) as response:
        return response.read()


def download(name: str, target_dir: Path, fetch: Callable[[str], bytes] | None = None) -> Path:
    """Download the official ``name``.zip into ``target_dir`` and verify it before keeping it."""
    url = OFFICIAL_URL.format(name=name)
    log.info("omniglot_download", url=url)
    try:
        data = (fetch or _fetch)(url)
    except OSError as exc:
        raise DataNotFoundError(
            f"Omniglot {name}.zip was not found ({', '.join(map(str, search_dirs()))}) and could "
            f"not be downloaded from {url} ({exc}); put the two zips in a folder and pass "
            "--data-dir or set NMHW_DATA_DIR"
        ) from None
    path = target_dir / f"{name}.zip"
    partial = target_dir / f".{name}.zip.partial"
    atomic_write_bytes(partial, data)
    try:
        verify_zip(partial, name)
    except ChecksumError:
        partial.unlink(missing_ok=True)
        raise
    os.replace(partial, path)
    return path


def find(name: str, data_dir: str | os.PathLike[str] | None = None) -> Path | None:
    """The zip or extracted folder of ``name`` in the :func:`search_dirs`, or None."""
    for d in search_dirs(data_dir):
        if (d / f"{name}.zip").is_file():
            return d / f"{name}.zip"
        if (d / name).is_dir():
            return d / name
    return None


def locate(name: str, data_dir: str | os.PathLike[str] | None = None) -> Path:
    """The zip or extracted folder of ``name``; downloaded into the cache if no folder is named."""
    found = find(name, data_dir)
    if found is not None:
        return found
    named = _named_folder(data_dir)
    if named is not None:
        raise DataNotFoundError(
            f"{named}: neither that folder nor its omniglot/ subfolder holds {name}.zip or "
            f"{name}/ ({', '.join(map(str, search_dirs(data_dir)))}); name the folder that holds "
            "images_background.zip and images_evaluation.zip (or their extracted folders), "
            "or its parent"
        )
    return download(name, cache_dir() / "omniglot")


def _require_resize(resize: str) -> None:
    if resize not in RESIZES:
        raise ConfigError(f"unknown resize {resize!r}; use one of {', '.join(RESIZES)}")


def source_key(sources: dict[str, Path]) -> str:
    """A digest of the source files: a zip's sha256, an extracted folder's PNG names, sizes and
    modification times (reading every PNG would cost more than the cache saves)."""
    h = hashlib.sha256()
    for name, path in sorted(sources.items()):
        h.update(name.encode())
        if path.suffix == ".zip":
            h.update(file_digest(path, "sha256").encode())
        else:
            for png in sorted(path.glob("*/*/*.png")):
                stat = png.stat()
                h.update(f"{png.relative_to(path)}:{stat.st_size}:{stat.st_mtime_ns};".encode())
    return h.hexdigest()[:16]


def _png_to_array(data: bytes, resize: Resize = "pil-bilinear") -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as img:
        gray = img.convert("L")
        if resize == "pil-bilinear":
            small = gray.resize((IMAGE_SIZE, IMAGE_SIZE), Image.Resampling.BILINEAR)
            return np.asarray(small, dtype=np.uint8)
        full = torch.from_numpy(np.array(gray, dtype=np.float32))[None, None]
    small = torch.nn.functional.interpolate(
        full, size=(IMAGE_SIZE, IMAGE_SIZE), mode="bilinear", align_corners=False, antialias=False
    )
    return small[0, 0].round().clamp(0, 255).to(torch.uint8).numpy()


def _read_split(source: Path, name: str) -> dict[tuple[str, str], list[tuple[str, bytes]]]:
    """{(alphabet, character): [(file name, png bytes), ...]} from a zip or a folder."""
    groups: dict[tuple[str, str], list[tuple[str, bytes]]] = {}
    if source.suffix == ".zip":
        verify_zip(source, name)
        with zipfile.ZipFile(source) as zf:
            for info in zf.infolist():
                parts = info.filename.split("/")
                if info.is_dir() or len(parts) != 4 or not parts[3].endswith(".png"):
                    continue
                groups.setdefault((parts[1], parts[2]), []).append((parts[3], zf.read(info)))
    else:
        for png in source.glob("*/*/*.png"):
            groups.setdefault((png.parts[-3], png.parts[-2]), []).append(
                (png.name, png.read_bytes())
            )
    if not groups:
        raise DataNotFoundError(
            f"{source}: no Omniglot images (<alphabet>/<character>/*.png) inside"
        )
    return groups


def preprocess(sources: dict[str, Path], resize: Resize = "pil-bilinear") -> Omniglot:
    """Decode and resize every image of both splits (≈ half a minute)."""
    _require_resize(resize)
    images, alphabets, characters, background = [], [], [], []
    for name in ZIP_NAMES:
        groups = _read_split(sources[name], name)
        for (alphabet, character), files in sorted(groups.items()):
            if len(files) != DRAWERS:
                raise StateError(
                    f"{name}/{alphabet}/{character}: {len(files)} images, expected {DRAWERS}"
                )
            try:
                images.append(np.stack([_png_to_array(b, resize) for _, b in sorted(files)]))
            except OSError as exc:  # PIL's UnidentifiedImageError among them
                raise StateError(
                    f"{name}/{alphabet}/{character}: an image does not decode ({exc}); "
                    "extract the dataset again from its zips"
                ) from None
            alphabets.append(alphabet)
            characters.append(character)
            background.append(name == "images_background")
    return Omniglot(
        images=torch.from_numpy(np.stack(images)),
        alphabets=tuple(alphabets),
        characters=tuple(characters),
        background=torch.tensor(background),
    )


CACHE_PREFIX = f"omniglot-{IMAGE_SIZE}x{IMAGE_SIZE}"


def load_omniglot(
    data_dir: str | os.PathLike[str] | None = None,
    *,
    resize: Resize = "pil-bilinear",
    refresh: bool = False,
) -> Omniglot:
    """The preprocessed dataset, from the cache file made with ``resize`` from the same source
    files if there is one, else built and cached (see the module doc for which folders are
    searched)."""
    _require_resize(resize)
    prefix = f"{CACHE_PREFIX}-{resize}"
    found = {name: find(name, data_dir) for name in ZIP_NAMES}
    if None in found.values() and _named_folder(data_dir) is None and not refresh:
        cached = sorted(cache_dir().glob(f"{prefix}-*.pt"), key=lambda p: p.stat().st_mtime)
        data = _read_cache(cached[-1]) if cached else None
        if data is not None:  # nothing to check it against: say which file stands in for them
            log.warning(
                "omniglot_cache_used_without_sources",
                path=str(cached[-1]),
                searched=[str(d) for d in search_dirs()],
            )
            return data
    sources = {name: path or locate(name, data_dir) for name, path in found.items()}
    log.info("omniglot_sources", files={name: str(path) for name, path in sources.items()})
    path = cache_dir() / f"{prefix}-{source_key(sources)}.pt"
    data = _read_cache(path) if path.is_file() and not refresh else None
    if data is not None:
        log.info("omniglot_cache_used", path=str(path))
        return data
    data = preprocess(sources, resize)
    save_state(
        {
            "format": CACHE_FORMAT,
            "images": data.images,
            "alphabets": list(data.alphabets),
            "characters": list(data.characters),
            "background": data.background,
            "sources": {name: str(p) for name, p in sources.items()},
        },
        path,
    )
    log.info("omniglot_cached", path=str(path), characters=len(data))
    return data


def _read_cache(path: Path) -> Omniglot | None:
    """The dataset in a cache file, or None (logged) for one of another format."""
    state = load_state(path)
    if not isinstance(state, dict) or state.get("format") != CACHE_FORMAT:
        log.warning("omniglot_cache_stale", path=str(path))
        return None
    return Omniglot(
        images=state["images"],
        alphabets=tuple(state["alphabets"]),
        characters=tuple(state["characters"]),
        background=state["background"],
    )


SPLITS = ("background", "finn")


def split_classes(data: Omniglot, split: str = "background") -> tuple[torch.Tensor, torch.Tensor]:
    """(meta-training, meta-test) images, each (characters, 20, 28, 28) uint8.

    ``background``: the 30 background alphabets (964 characters) for meta-training, the 20
    evaluation alphabets (659) for testing — the authors' protocol (SPEC §3a).
    ``finn``: Finn et al.'s sizes — all 1,623 characters shuffled (seed 1), 1,200 / 423.
    """
    if split == "background":
        return data.images[data.background], data.images[~data.background]
    if split == "finn":
        order = torch.randperm(len(data), generator=torch.Generator().manual_seed(1))
        return data.images[order[:1200]], data.images[order[1200:]]
    raise ConfigError(f"unknown Omniglot split {split!r}; use one of {', '.join(SPLITS)}")
