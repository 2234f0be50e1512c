"""Disk-backed image stacks: keep an (F, H, W, C) float32 stack out of the process's memory.

The outdoor pipeline produces two stacks as large as its input (the diffuse component and the
sky-free frames) that the user and ``OutdoorResult.save`` read frame by frame. Kept in memory
they are each a whole stack of resident memory; a `SpilledStack` keeps them in an anonymous
temporary file instead (``tempfile.TemporaryFile``: unlinked at once, so nothing is ever left
on disk, even after a crash; the space is freed when the last reference goes).

Reads and writes go through ``pread``/``pwrite`` on whole row blocks or frames: the data pass
through the kernel's page cache (reclaimable, not part of the process's resident set) and only
the block being worked on is in the process's memory. `SpilledStack.array` gives the whole
stack as a ``numpy.memmap`` for the user: pages it touches count as (file-backed, clean or
written back, reclaimable) resident memory only while mapped.
"""

from __future__ import annotations

import errno
import os
import tempfile
from collections.abc import Iterator

import numpy as np

from solargonio.errors import InputError

#: Rows per block of the block-wise passes: about 1/16 of a 1 MP stack per block (18 MB for
#: 24 frames), few enough calls that the per-call overhead is nothing.
DEFAULT_BLOCK_BYTES = 24 * 2**20


class SpilledStack:
    """An (F, H, W, C) float32 stack in an anonymous temporary file, frame-major like numpy.

    Parameters
    ----------
    shape : (F, H, W, C)
    directory : path, optional
        Where the temporary file lives (default: the system's temporary directory). Choose a
        disk, not a RAM-backed tmpfs, or the stack stays in memory after all.
    """

    dtype = np.dtype(np.float32)

    def __init__(self, shape, directory=None):
        self.shape = tuple(int(s) for s in shape)
        if len(self.shape) != 4:
            raise ValueError(f"SpilledStack: expected (F, H, W, C), got {self.shape}")
        self._file = tempfile.TemporaryFile(
            prefix=".solargonio-spill.", dir=None if directory is None else os.fspath(directory)
        )
        self._fd = self._file.fileno()
        self.frame_bytes = int(np.prod(self.shape[1:])) * self.dtype.itemsize
        self.row_bytes = self.shape[2] * self.shape[3] * self.dtype.itemsize
        _reserve(self._fd, self.frame_bytes * self.shape[0], directory)
        self._array: np.memmap | None = None

    @property
    def nbytes(self) -> int:
        """Size of the stack [bytes]."""
        return self.frame_bytes * self.shape[0]

    def row_blocks(self, block_bytes: int | None = None) -> Iterator[tuple[int, int]]:
        """``(r0, r1)`` row ranges covering the image, each about ``block_bytes`` of stack
        (default `DEFAULT_BLOCK_BYTES`)."""
        block_bytes = DEFAULT_BLOCK_BYTES if block_bytes is None else int(block_bytes)
        rows = max(1, block_bytes // max(self.row_bytes * self.shape[0], 1))
        h = self.shape[1]
        for r0 in range(0, h, rows):
            yield r0, min(h, r0 + rows)

    def _offset(self, f: int, r0: int) -> int:
        return f * self.frame_bytes + r0 * self.row_bytes

    def write_rows(self, r0: int, block: np.ndarray) -> None:
        """Store ``block`` (F, rows, W, C) as rows ``r0 : r0 + rows`` of every frame."""
        block = np.ascontiguousarray(block, dtype=self.dtype)
        if block.shape[0] != self.shape[0] or block.shape[2:] != self.shape[2:]:
            raise ValueError(f"write_rows: block {block.shape} does not fit stack {self.shape}")
        for f in range(self.shape[0]):
            _pwrite_all(self._fd, memoryview(block[f]).cast("B"), self._offset(f, r0))

    def write_frame(self, f: int, frame: np.ndarray) -> None:
        """Store frame ``f`` (H, W, C)."""
        frame = np.ascontiguousarray(frame, dtype=self.dtype)
        if frame.shape != self.shape[1:]:
            raise ValueError(f"write_frame: frame {frame.shape} does not fit stack {self.shape}")
        _pwrite_all(self._fd, memoryview(frame).cast("B"), self._offset(f, 0))

    def read_rows(self, r0: int, r1: int) -> np.ndarray:
        """Rows ``r0 : r1`` of every frame, a new (F, r1 - r0, W, C) array."""
        out = np.empty((self.shape[0], r1 - r0, *self.shape[2:]), self.dtype)
        for f in range(self.shape[0]):
            _pread_into(self._fd, memoryview(out[f]).cast("B"), self._offset(f, r0))
        return out

    def read_frame(self, f: int) -> np.ndarray:
        """Frame ``f``, a new (H, W, C) array (the process maps nothing of the file)."""
        if not -self.shape[0] <= f < self.shape[0]:
            raise IndexError(f"frame {f} of {self.shape[0]}")
        out = np.empty(self.shape[1:], self.dtype)
        _pread_into(self._fd, memoryview(out).cast("B"), self._offset(f % self.shape[0], 0))
        return out

    def __getitem__(self, f):
        """``stack[f]`` for a frame index: `read_frame` (frame loops read the file as they go)."""
        if isinstance(f, (int, np.integer)):
            return self.read_frame(int(f))
        raise TypeError("SpilledStack: index one frame (stack[f]); use .array for slices")

    def read_pixel(self, y: int, x: int) -> np.ndarray:
        """The (F, C) sequence of one pixel, a new array."""
        out = np.empty((self.shape[0], self.shape[3]), self.dtype)
        at = (y * self.shape[2] + x) * self.shape[3] * self.dtype.itemsize
        for f in range(self.shape[0]):
            _pread_into(self._fd, memoryview(out[f]).cast("B"), f * self.frame_bytes + at)
        return out

    def read_all(self) -> np.ndarray:
        """The whole stack, a new in-memory (F, H, W, C) array."""
        out = np.empty(self.shape, self.dtype)
        for f in range(self.shape[0]):
            _pread_into(self._fd, memoryview(out[f]).cast("B"), self._offset(f, 0))
        return out

    @property
    def array(self) -> np.memmap:
        """The whole stack as a writable ``numpy.memmap`` (shared with the file: what is
        written into it is what `read_frame` returns). One object per stack."""
        if self._array is None:
            self._array = np.memmap(self._file, dtype=self.dtype, mode="r+", shape=self.shape)
        return self._array

    def backs(self, arr) -> bool:
        """Whether ``arr`` is this stack's `array` (so frame reads may bypass the mapping)."""
        return self._array is not None and arr is self._array

    @classmethod
    def from_array(cls, stack: np.ndarray, directory=None) -> SpilledStack:
        """A spilled copy of an in-memory (F, H, W, C) stack, written frame by frame."""
        out = cls(stack.shape, directory)
        for f in range(stack.shape[0]):
            out.write_frame(f, stack[f])
        return out


class SpilledArrays:
    """Named arrays parked in one anonymous temporary file until `restore` (a stage that does
    not need them runs without them in memory).

    Parameters
    ----------
    arrays : mapping of name -> numpy.ndarray
    directory : path, optional
        As for `SpilledStack`.
    """

    def __init__(self, arrays, directory=None):
        self._file = tempfile.TemporaryFile(
            prefix=".solargonio-spill.", dir=None if directory is None else os.fspath(directory)
        )
        fd = self._file.fileno()
        self._meta: dict[str, tuple[int, tuple, np.dtype]] = {}
        arrays = {name: np.ascontiguousarray(arr) for name, arr in arrays.items()}
        _reserve(fd, sum(arr.nbytes for arr in arrays.values()), directory)
        offset = 0
        for name, arr in arrays.items():
            self._meta[name] = (offset, arr.shape, arr.dtype)
            if arr.nbytes:
                _pwrite_all(fd, memoryview(arr.reshape(-1)).cast("B"), offset)
            offset += arr.nbytes
        self.nbytes = offset

    @property
    def names(self) -> list[str]:
        """The parked arrays' names."""
        return list(self._meta)

    def restore(self) -> dict:
        """The arrays again (new, writable copies with the same values); closes the file."""
        out = {}
        fd = self._file.fileno()
        for name, (offset, shape, dtype) in self._meta.items():
            arr = np.empty(shape, dtype)
            if arr.nbytes:
                _pread_into(fd, memoryview(arr.reshape(-1)).cast("B"), offset)
            out[name] = arr
        self._file.close()
        return out


def _reserve(fd: int, nbytes: int, directory) -> None:
    """Give the spill file its size with the disk space allocated now: a sparse file would
    fail later, in the middle of a stage (or with SIGBUS through the memory map), when the
    disk fills up. A full disk is a clear error naming the folder, before any work."""
    try:
        try:
            os.posix_fallocate(fd, 0, max(nbytes, 1))
        except (AttributeError, OSError) as err:
            # No posix_fallocate (e.g. macOS) or a file system without it: the size at least.
            if isinstance(err, OSError) and err.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                raise
            os.ftruncate(fd, nbytes)
    except OSError as err:
        if err.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
            raise
        where = tempfile.gettempdir() if directory is None else os.fspath(directory)
        raise InputError(
            f"spill folder {where}: no room for {nbytes / 2**20:.0f} MB of temporary stack "
            "data; free disk space there (or set TMPDIR) or run with spill=False"
        ) from None


def _preadv(fd: int, buf: memoryview, offset: int) -> int:
    if hasattr(os, "preadv"):
        return os.preadv(fd, [buf], offset)
    data = os.pread(fd, len(buf), offset)  # no preadv (e.g. macOS < 11): one copy more
    buf[: len(data)] = data
    return len(data)


def _pwrite_all(fd: int, buf: memoryview, offset: int) -> None:
    while len(buf):
        n = os.pwrite(fd, buf, offset)
        buf, offset = buf[n:], offset + n


def _pread_into(fd: int, buf: memoryview, offset: int) -> None:
    while len(buf):
        n = _preadv(fd, buf, offset)
        if n == 0:
            raise OSError("spill file shorter than expected")
        buf, offset = buf[n:], offset + n
