"""Atomic outputs: a failed run leaves no half-written file (DESIGN.md, Conventions).

Two tools:

* `atomic_write(path)`: a context manager yielding a temporary path beside
  ``path``; on success the file is fsynced and renamed over ``path``, on error it
  is removed.
* `OutputDir(out)`: stage a whole result directory. Files are written under a
  hidden staging directory beside ``out`` and moved into ``out`` only when
  `commit` is called, so an error mid-run leaves ``out`` as it was.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path; rename it to ``path`` when the block succeeds.

    The temporary file keeps ``path``'s suffix so that writers that look at the
    extension (EXR, PNG, PLY) pick the right format.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent
    )
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


class OutputDir:
    """A result directory written all at once.

    Use as a context manager::

        with OutputDir(out) as staging:
            write_exr(staging / "normals.exr", normals)
        # on normal exit the files are moved into ``out``; on an exception
        # the staging directory is deleted and ``out`` is untouched.

    Files already in ``out`` that the run does not write are left alone;
    files it does write replace the old ones.
    """

    def __init__(self, out: str | os.PathLike):
        self.out = Path(out)
        self.staging: Path | None = None

    def __enter__(self) -> Path:
        parent = self.out.resolve().parent
        parent.mkdir(parents=True, exist_ok=True)
        self.staging = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.staging.", dir=parent))
        return self.staging

    def __exit__(self, exc_type, exc, tb) -> bool:
        assert self.staging is not None
        try:
            if exc_type is None:
                self.commit()
        finally:
            shutil.rmtree(self.staging, ignore_errors=True)
        return False

    def commit(self) -> None:
        """Move every staged file into ``out`` (each move is an atomic rename)."""
        assert self.staging is not None
        self.out.mkdir(parents=True, exist_ok=True)
        for src in sorted(self.staging.rglob("*")):
            rel = src.relative_to(self.staging)
            dst = self.out / rel
            if src.is_dir():
                dst.mkdir(parents=True, exist_ok=True)
            else:
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(src, dst)
