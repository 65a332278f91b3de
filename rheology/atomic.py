"""Atomic file writes: write to a temporary file in the same directory, then ``os.replace``.

A reader (or a run killed half-way) therefore sees either the old complete file or the new
complete file, never a truncated one. Used by every writer of results, checkpoints, profiles
and plots in the project.

The temporary file is created with mode ``0o666`` so the operating system applies the
process umask, exactly as for ``open(path, "w")``; ``tempfile.mkstemp`` would create a
private ``0o600`` file that would then be renamed onto ``path``.
"""

from __future__ import annotations

import os
import secrets
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Iterator

__all__ = ["atomic_path", "atomic_open", "atomic_write_text"]

_MAX_NAME_ATTEMPTS = 100


def _create_temporary(path: Path, suffix: str) -> Path:
    """Create an empty, new file next to ``path`` (mode 0666 & ~umask) and return its path."""
    for _ in range(_MAX_NAME_ATTEMPTS):
        candidate = path.with_name(f"{path.name}.{secrets.token_hex(4)}{suffix}")
        try:
            fd = os.open(candidate, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return candidate
    raise FileExistsError(  # pragma: no cover - needs 100 name collisions in a row
        f"could not create a temporary file next to {str(path)!r}"
    )


@contextmanager
def atomic_path(
    path: str | os.PathLike,
    *,
    suffix: str = ".tmp",
    make_parents: bool = False,
    fsync: bool = False,
) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success ``os.replace`` it onto ``path``.

    Write the new content to the yielded path (with any library: ``open``, ``h5py.File``,
    ``savefig``, ...) and close it before the ``with`` block ends. If the block raises, the
    temporary file is removed, ``path`` is left as it was, and the exception propagates.

    Parameters
    ----------
    path : str or os.PathLike
        Final destination. Its directory must exist unless ``make_parents`` is true.
    suffix : str, optional
        Ending of the temporary file's name (some libraries choose a format by it).
    make_parents : bool, optional
        Create missing parent directories first.
    fsync : bool, optional
        ``fsync`` the temporary file before the rename, so the new content is on disk
        before it replaces the old (for checkpoints that must survive a power cut).

    Yields
    ------
    pathlib.Path
        The temporary file, created empty with mode ``0o666 & ~umask``.

    Raises
    ------
    FileNotFoundError
        If the directory of ``path`` does not exist and ``make_parents`` is false.
    """
    path = Path(path)
    directory = path.parent
    if make_parents:
        directory.mkdir(parents=True, exist_ok=True)
    elif not directory.is_dir():
        raise FileNotFoundError(f"directory {str(directory)!r} for {path.name!r} does not exist")
    tmp = _create_temporary(path, suffix)
    try:
        yield tmp
        if fsync:
            with open(tmp, "rb+") as raw:
                os.fsync(raw.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextmanager
def atomic_open(
    path: str | os.PathLike,
    mode: str = "w",
    *,
    encoding: str | None = None,
    **options,
) -> Iterator[IO]:
    """Open a file for writing that replaces ``path`` atomically when the block succeeds.

    ``mode`` is ``"w"`` (text) or ``"wb"`` (binary); ``options`` are those of
    :func:`atomic_path`. The handle is closed before the rename.

    Raises
    ------
    ValueError
        If ``mode`` is not ``"w"`` or ``"wb"``.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    with atomic_path(path, **options) as tmp:
        with open(tmp, mode, encoding=encoding) as handle:
            yield handle


def atomic_write_text(
    path: str | os.PathLike, text: str, *, encoding: str | None = None, **options
) -> Path:
    """Write ``text`` to ``path`` atomically and return ``path`` as a :class:`~pathlib.Path`.

    ``options`` are those of :func:`atomic_path`.
    """
    with atomic_open(path, "w", encoding=encoding, **options) as handle:
        handle.write(text)
    return Path(path)
