"""Writing outputs safely: atomic files, staged folders and one rule for existing outputs.

Every file the toolkit writes goes through a temporary file in the same folder, flushed and ``fsync``-ed, then
``os.replace``-d over the target: a crash leaves either the previous file or the new one, never a torn one,
and the temporary file is removed on any error. A command that writes several files stages them in a
temporary folder beside its output and moves them in only when all are written (:func:`staged_folder`).

:func:`check_output` is the one ``--force`` rule of the command line: an existing output is replaced only
with ``--force``; an output that is, contains or lies inside one of the command's inputs is refused even
with ``--force``; an output whose folder cannot be written is refused before any work starts.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
from pathlib import Path
from typing import IO, Iterable, Iterator

from .errors import ConfigError

__all__ = ["atomic_path", "atomic_file", "atomic_write_text", "atomic_write_bytes", "atomic_save_npz",
           "check_output", "staged_folder"]


def _temp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")


def _fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (best effort: not every file system lets a folder be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_error(path: Path, err: OSError) -> ConfigError:
    return ConfigError(f"cannot write {path}: {err.strerror or err}")


@contextlib.contextmanager
def atomic_path(path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to (by a library that wants a file name: ``torch.save``,
    ``savefig``); on leaving the block it is fsync-ed and renamed onto ``path``, on any error removed.

    The file keeps the permissions of the file it replaces (else the umask's default). The folder is created.

    Raises
    ------
    ConfigError
        The file or its folder cannot be written (an ``OSError`` of the writer or of the rename), naming ``path``.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = _temp_name(path)
        os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
    except OSError as err:
        raise _write_error(path, err) from err
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        if path.is_file():
            shutil.copymode(path, tmp)
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(err, OSError):
            raise _write_error(path, err) from err
        raise
    _fsync_dir(path.parent)


@contextlib.contextmanager
def atomic_file(path, mode: str = "wb", *, encoding: str | None = None) -> Iterator[IO]:
    """An open temporary file beside ``path`` (``mode`` ``"wb"`` or ``"w"``), flushed, fsync-ed and renamed onto
    ``path`` when the block ends, removed on any error (see :func:`atomic_path`)."""
    if mode not in ("w", "wb"):
        raise ConfigError(f"atomic_file mode must be 'w' or 'wb', got {mode!r}")
    with atomic_path(path) as tmp:
        with open(tmp, mode, encoding=encoding if mode == "w" else None) as fh:
            yield fh
            fh.flush()


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file, fsync, rename); return the path.

    Raises
    ------
    ConfigError
        The file cannot be written (the message names it); the previous file is then intact.
    """
    with atomic_file(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def atomic_write_text(path, text: str, *, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (temporary file, fsync, rename); return the path.

    Raises
    ------
    ConfigError
        The file cannot be written (the message names it); the previous file is then intact.
    """
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_save_npz(path, **arrays) -> Path:
    """``numpy.savez`` (uncompressed) of ``arrays`` to ``path`` atomically; return the path (no suffix added).

    Raises
    ------
    ConfigError
        The file cannot be written (the message names it); the previous file is then intact.
    """
    import numpy as np

    with atomic_file(path, "wb") as fh:
        np.savez(fh, **arrays)
    return Path(path)


# ---------------------------------------------------------------------------------------------- the rule
def _resolved(path) -> Path:
    return Path(path).expanduser().resolve()


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _is_within(inner: Path, outer: Path) -> bool:
    return inner == outer or outer in inner.parents


def check_output(path, *, force: bool, inputs: Iterable = (), what: str = "output", flag: str = "--out",
                 folder: bool = False) -> Path:
    """Check, before any work, that a command may write ``path``; return it.

    Parameters
    ----------
    path : path
        The output file (or folder, with ``folder=True``).
    force : bool
        The command's ``--force``: replace an existing output.
    inputs : iterable of path or None
        Every file (or folder) the command reads; ``None`` entries are skipped.
    what : str
        What the output is, for the messages ("metrics file", "output folder").
    flag : str
        The option (or config key) that names the output, for the messages.
    folder : bool
        The output is a folder: an existing empty folder counts as free; an existing file at ``path`` is refused.

    Raises
    ------
    ConfigError
        ``path`` is one of the inputs, holds one, or is an existing part of an input folder ("would overwrite
        its input", even with ``force``); ``path`` exists and not ``force`` ("exists: choose another ... or
        pass --force"); it is a file where a folder is wanted or the other way round; its folder (the nearest
        existing one) is not a folder or is not writable.
    """
    path = Path(path).expanduser()
    target = _resolved(path)
    for inp in inputs:
        if inp is None:
            continue
        src = _resolved(inp)
        if target == src or _same_file(path, Path(inp)):
            raise ConfigError(f"{what} {path} would overwrite its input {inp}: choose another {flag}")
        if _is_within(src, target):
            raise ConfigError(f"{what} {path} would overwrite its input {inp}, which is inside it: "
                              f"choose another {flag}")
        if src.is_dir() and _is_within(target, src) and target.exists():
            raise ConfigError(f"{what} {path} would overwrite part of its input {inp}: choose another {flag}")
    if path.exists() or path.is_symlink():
        if folder and not path.is_dir():
            raise ConfigError(f"{what} {path} is a file, not a folder: choose another {flag}")
        if not folder and path.is_dir():
            raise ConfigError(f"{what} {path} is a folder, not a file: choose another {flag}")
        occupied = not path.is_dir() or any(path.iterdir())
        if occupied and not force:
            raise ConfigError(f"{what} {path} exists: choose another {flag} or pass --force to replace it")
    existing = target.parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(f"cannot write {what} {path}: {existing} is not a folder")
    writable = [existing] + ([target] if folder and target.is_dir() else [])
    for d in writable:
        if not os.access(d, os.W_OK | os.X_OK):
            raise ConfigError(f"cannot write {what} {path}: folder {d} is not writable")
    return path


# ---------------------------------------------------------------------------------------------- folders
def _merge(staged: Path, dest: Path, last: tuple[str, ...]) -> None:
    """Move every file of ``staged`` into ``dest`` (same relative paths, each by one ``os.replace``), the
    relative paths in ``last`` after the others (a folder's index file goes in when its data are there)."""
    files = sorted(p for p in staged.rglob("*") if p.is_file() or p.is_symlink())
    rel = [p.relative_to(staged) for p in files]
    order = sorted(range(len(files)), key=lambda i: str(rel[i]) in last)
    for i in order:
        dst = dest / rel[i]
        dst.parent.mkdir(parents=True, exist_ok=True)
        if dst.is_dir() and not dst.is_symlink():
            raise ConfigError(f"cannot write {dst}: it is a folder")
        os.replace(files[i], dst)
    _fsync_dir(dest)


@contextlib.contextmanager
def staged_folder(path, *, last: Iterable[str] = ()) -> Iterator[Path]:
    """A temporary folder beside ``path`` to write a command's files into; when the block ends they are moved
    into ``path`` (which is created: a new folder is renamed into place in one step; into an existing one each
    file is replaced in one step and other files are left alone), on any error the temporary folder is removed
    and ``path`` is untouched.

    Parameters
    ----------
    path : path
        The output folder.
    last : iterable of str
        Relative paths moved after the others (into an existing folder).

    Raises
    ------
    ConfigError
        The folder cannot be created or written (an ``OSError``), naming ``path``.
    """
    path = Path(path)
    last = tuple(str(Path(p)) for p in last)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = _temp_name(path)
        os.mkdir(tmp, 0o777)
    except OSError as err:
        raise _write_error(path, err) from err
    try:
        yield tmp
        if path.is_dir() and not path.is_symlink() and not any(path.iterdir()):
            path.rmdir()
        if not path.exists():
            os.replace(tmp, path)
            _fsync_dir(path.parent)
        else:
            if not path.is_dir():
                raise ConfigError(f"cannot write the output folder {path}: it is a file")
            _merge(tmp, path, last)
    except OSError as err:
        raise _write_error(path, err) from err
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
