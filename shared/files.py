"""Atomic file output: a file appears under its final name complete, or not at all.

Every output the tools write (arrays, meshes, recordings, images, JSON) goes through `atomic_write`: the
writer fills a temporary file in the destination folder, which then replaces the final name with
`os.replace` (atomic on POSIX within one file system). A writer that raises, or a process killed
mid-write, never leaves a truncated file that a later run would read as valid; on an exception the
temporary file is removed. (Surviving a power cut would also need fsync; these are tool outputs, not a
database, so that cost is not paid.)
"""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path
from typing import IO, Iterator

import numpy as np


def _temp_name(final: Path) -> Path:
    # Same folder (os.replace must not cross file systems), hidden, unique, and ending in the final suffix:
    # writers that choose the format from the extension (cv2.imwrite, rerun) must see the right one.
    return final.with_name(f".{final.name}.{secrets.token_hex(6)}.tmp{final.suffix}")


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str | None = None) -> Iterator[Path | IO]:
    """Write `path` atomically.

    mode None: yields a temporary Path for writers that take a file name; the block must leave a file
    there. mode "wb"/"w": yields an open file object (text mode is UTF-8). Either way the result replaces
    `path` when the block ends normally and is deleted when it raises.
    """
    final = Path(path)
    tmp = _temp_name(final)
    try:
        if mode is None:
            yield tmp
        else:
            if mode not in ("w", "wb"):
                raise ValueError(f"atomic_write mode must be 'w' or 'wb', got {mode!r}")
            # "x": never clobber a stranger's file; the default permissions (umask) apply, unlike mkstemp's 0600.
            with open(tmp, mode.replace("w", "x"), **({} if "b" in mode else {"encoding": "utf-8"})) as fh:
                yield fh
        if not tmp.is_file():
            raise OSError(f"{final}: the writer produced no file")
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def _with_suffix(path: str | os.PathLike, suffix: str) -> Path:
    """numpy's rule for np.save/np.savez file names: the suffix is appended unless already there."""
    p = Path(path)
    return p if p.name.endswith(suffix) else p.with_name(p.name + suffix)


def save_npz(path: str | os.PathLike, **arrays) -> Path:
    """np.savez to `path` (".npz" appended when missing, as numpy does); returns the final path."""
    final = _with_suffix(path, ".npz")
    with atomic_write(final, "wb") as fh:  # a file object: numpy appends no suffix to it
        np.savez(fh, **arrays)
    return final


def save_npy(path: str | os.PathLike, array) -> Path:
    """np.save to `path` (".npy" appended when missing); returns the final path. Never pickles."""
    final = _with_suffix(path, ".npy")
    with atomic_write(final, "wb") as fh:
        np.save(fh, np.asarray(array), allow_pickle=False)
    return final


def write_text(path: str | os.PathLike, text: str) -> Path:
    with atomic_write(path, "w") as fh:
        fh.write(text)
    return Path(path)


def write_image(path: str | os.PathLike, image: np.ndarray) -> Path:
    """cv2.imwrite, format from the extension; raises instead of returning False when it cannot write."""
    import cv2

    with atomic_write(path) as tmp:
        try:
            ok = cv2.imwrite(str(tmp), image)
        except cv2.error as exc:  # e.g. no encoder for the extension
            raise OSError(f"{path}: OpenCV could not write this image: {exc}") from None
        if not ok:
            raise OSError(f"{path}: OpenCV could not write this image ({image.dtype} {image.shape})")
    return Path(path)


def save_torch(path: str | os.PathLike, obj) -> Path:
    """torch.save of `obj` (a checkpoint dict) to `path`, atomically."""
    import torch

    with atomic_write(path, "wb") as fh:
        torch.save(obj, fh)
    return Path(path)
