"""The capture folder: frames written atomically, logs appended durably, resumable.

Layout (the ingestion contract of `solargonio.timelapse` and `solargonio.rig`)::

    FOLDER/frames/000000.exr ...   frames, numbered in capture order
    FOLDER/frames.csv              file,time,exposure_s[,light_deg]  (one row per frame taken)
    FOLDER/missed.csv              slot,reason                        (one row per slot not taken)
    FOLDER/capture.log             every fault, retry and reconnect
    FOLDER/scene.toml | rig.toml   written when capture starts

Each frame is written to a hidden temporary file in ``frames/``, fsynced and
renamed, and only then is its row appended (and fsynced) to frames.csv, so a
crash at any instant leaves either a complete frame with its row or neither
(a crash between the rename and the row leaves a frame file without a row: it
is kept, not listed, and numbering continues past it; a stray temporary file
is removed on resume). Restarting with the same folder resumes after the last recorded slot
without duplicating or overwriting anything.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import os
import secrets
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from solargonio.errors import InputError


class DiskFullError(OSError):
    """No space left for the next frame: capture stops cleanly."""


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def is_disk_full(err: OSError) -> bool:
    """Whether ``err`` means the filesystem is full (or the quota exhausted)."""
    return err.errno in (errno.ENOSPC, errno.EDQUOT)


@dataclass
class FrameRecord:
    """One row of frames.csv."""

    file: str
    time: datetime
    exposure_s: float | None = None
    light_deg: float | None = None


class CaptureFolder:
    """Durable writer of a capture folder.

    Parameters
    ----------
    root : Path
        The folder; created if missing.
    extra_columns : list of str
        Columns after ``file,time,exposure_s`` (``["light_deg"]`` for the rig).
    """

    FRAMES_CSV = "frames.csv"
    MISSED_CSV = "missed.csv"

    def __init__(self, root: str | os.PathLike, extra_columns: tuple[str, ...] = ()):
        self.root = Path(root)
        self.frames_dir = self.root / "frames"
        self.columns = ("file", "time", "exposure_s", *extra_columns)
        self.records: list[FrameRecord] = []
        self.missed: list[tuple[datetime, str]] = []

    # -- opening and resuming -------------------------------------------------

    def open(self) -> None:
        """Create the folder, or read back what an earlier run recorded."""
        self.frames_dir.mkdir(parents=True, exist_ok=True)
        for stray in self.frames_dir.glob(".*.tmp*"):
            stray.unlink()
        csv_path = self.root / self.FRAMES_CSV
        if csv_path.exists():
            self.records = self._read_frames_csv(csv_path)
        else:
            self._write_header(csv_path, self.columns)
        missed_path = self.root / self.MISSED_CSV
        if missed_path.exists():
            with open(missed_path, newline="") as fh:
                for row in csv.DictReader(fh):
                    self.missed.append((datetime.fromisoformat(row["slot"]), row["reason"]))
        else:
            self._write_header(missed_path, ("slot", "reason"))

    def _read_frames_csv(self, path: Path) -> list[FrameRecord]:
        records = []
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in self.columns if c not in (reader.fieldnames or [])]
            if missing:
                raise InputError(
                    f"{path}: missing column(s) {', '.join(missing)}; this folder was not written by this capture mode, use another --out"
                )
            for line, row in enumerate(reader, start=2):
                try:
                    records.append(
                        FrameRecord(
                            file=row["file"],
                            time=datetime.fromisoformat(row["time"]),
                            exposure_s=float(row["exposure_s"]) if row.get("exposure_s") else None,
                            light_deg=float(row["light_deg"]) if row.get("light_deg") else None,
                        )
                    )
                except (ValueError, TypeError) as err:
                    raise InputError(
                        f"{path}, line {line}: malformed row ({err}); fix or remove the row to resume"
                    ) from err
        return records

    @staticmethod
    def _write_header(path: Path, columns: tuple[str, ...]) -> None:
        tmp = path.with_name(f".{path.name}.tmp")
        with open(tmp, "w", newline="") as fh:
            csv.writer(fh).writerow(columns)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)

    @property
    def recorded_slots(self) -> set[datetime]:
        """Slot times already taken or recorded as missed."""
        return {r.time for r in self.records} | {m[0] for m in self.missed}

    @property
    def last_slot(self) -> datetime | None:
        """The latest slot recorded (taken or missed), or None for a new folder."""
        slots = self.recorded_slots
        return max(slots) if slots else None

    def next_index(self) -> int:
        """Number for the next frame file: one past the highest on disk."""
        numbers = [int(p.stem) for p in self.frames_dir.iterdir() if p.stem.isdigit()]
        return max(numbers) + 1 if numbers else 0

    # -- writing ------------------------------------------------------------------

    def temp_path(self, index: int, suffix: str) -> Path:
        """A fresh hidden temporary path for frame ``index`` (removed on resume if left).

        Unique per attempt: a hung camera call that was abandoned may still
        write its file later, and must not clobber the next attempt's.
        """
        return self.frames_dir / f".{index:06d}.{secrets.token_hex(4)}.tmp{suffix}"

    def commit_frame(self, tmp: Path, index: int, record: FrameRecord) -> Path:
        """fsync ``tmp``, rename it to its final name, then append its row."""
        final = self.frames_dir / f"{index:06d}{tmp.suffix.replace('.tmp', '')}"
        if final.exists():
            raise FileExistsError(f"{final} exists; refusing to overwrite a captured frame")
        try:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            os.replace(tmp, final)
            _fsync_dir(self.frames_dir)
            record.file = f"frames/{final.name}"
            self._append_row(self.root / self.FRAMES_CSV, self._row(record))
        except OSError as err:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            if is_disk_full(err):
                raise DiskFullError(err.errno, f"disk full while writing {final}") from err
            raise
        self.records.append(record)
        return final

    def record_missed(self, slot: datetime, reason: str) -> None:
        """Append a row to missed.csv: a slot whose frame could not be taken."""
        reason = " ".join(reason.split())
        try:
            self._append_row(self.root / self.MISSED_CSV, [slot.isoformat(), reason])
        except OSError as err:
            if is_disk_full(err):
                raise DiskFullError(
                    err.errno, f"disk full while writing {self.root / self.MISSED_CSV}"
                ) from err
            raise
        self.missed.append((slot, reason))

    def _row(self, record: FrameRecord) -> list[str]:
        row = [
            record.file,
            record.time.isoformat(),
            "" if record.exposure_s is None else f"{record.exposure_s:.9g}",
        ]
        if "light_deg" in self.columns:
            row.append("" if record.light_deg is None else f"{record.light_deg:.6f}")
        return row

    @staticmethod
    def _append_row(path: Path, row: list[str]) -> None:
        with open(path, "a", newline="") as fh:
            csv.writer(fh).writerow(row)
            fh.flush()
            os.fsync(fh.fileno())

    def write_text(self, name: str, text: str) -> None:
        """Write a small file (scene.toml, rig.toml) atomically."""
        path = self.root / name
        tmp = path.with_name(f".{path.name}.tmp")
        with open(tmp, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
