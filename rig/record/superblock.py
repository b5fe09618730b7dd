"""An HDF5 file's superblock, read and written without HDF5: the end-of-file address that tells a
truncated recording from a whole one, and the "open for writing" flag a killed recorder leaves
(:mod:`rig.record.recording`'s crash safety).

Follows the HDF5 file format specification, section II.A (the superblock) and its metadata checksum
(Bob Jenkins' lookup3). Everything here reads the bytes with ``os.pread``: nothing of HDF5 runs, so it
works on a file HDF5 would refuse or wait on.
"""

from __future__ import annotations

import errno
import os
import struct
from pathlib import Path
from typing import NamedTuple

from rig.record.errors import RecordingError, RecordingFormatError

__all__ = ["Superblock", "read_superblock", "clear_write_flag", "check_not_truncated"]

_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


class Superblock(NamedTuple):
    """What :func:`read_superblock` reads of an HDF5 file's superblock.

    Attributes
    ----------
    offset : int, bytes, where the superblock is (0, or 512, 1024, ... after a user block)
    version : int, 0 to 3
    size_of_offsets : int, bytes per file address (2, 4 or 8)
    base_address : int, bytes, absolute address that the file's addresses count from
    end_of_file : int, bytes: the size the file has. Unlike the other addresses it is stored absolute
        (HDF5 writes the relative end plus the base address, and compares it with the file's size on open)
    flags : int, the file consistency flags (bit 0: open for writing; versions 2/3 only, else 0)
    """

    offset: int
    version: int
    size_of_offsets: int
    base_address: int
    end_of_file: int
    flags: int


def read_superblock(fd: int) -> Superblock | None:
    """The superblock of the HDF5 file open as descriptor ``fd``; None if it isn't an HDF5 file.

    Follows the HDF5 file format specification, section II.A: the signature at 0, 512, 1024, 2048, ...;
    in versions 0 and 1 the end-of-file address is the third address after 24 (version 0) or 28
    (version 1) bytes, in versions 2 and 3 the third after 12 bytes. Reads the bytes with ``os.pread``:
    nothing of HDF5 runs, so it works on a file HDF5 would refuse or wait on.
    """
    size = os.fstat(fd).st_size
    offset = 0
    while offset + 48 <= size:
        head = os.pread(fd, 48 + 4 * 8, offset)
        if head[:8] == _HDF5_SIGNATURE:
            break
        offset = 512 if offset == 0 else 2 * offset
    else:
        return None
    version = head[8]
    if version in (0, 1):
        o, start, flags = head[13], (24 if version == 0 else 28), 0
    elif version in (2, 3):
        o, start, flags = head[9], 12, head[11]
    else:
        return None
    if o not in (2, 4, 8) or len(head) < start + 3 * o:
        return None

    def address(k: int) -> int:
        return int.from_bytes(head[start + k * o:start + (k + 1) * o], "little")

    base, eof = address(0), address(2)
    if eof == (1 << (8 * o)) - 1:  # the undefined address
        return None
    return Superblock(offset, version, o, base, eof, flags)


def _superblock_damage(fd: int, sb: Superblock | None) -> str:
    """What is wrong with the superblock of a file that starts like HDF5 ("" if nothing, or not HDF5)."""
    if sb is None:
        return "its HDF5 superblock is cut short or damaged" if os.pread(fd, 8, 0) == _HDF5_SIGNATURE else ""
    if sb.version in (2, 3):
        n = 12 + 4 * sb.size_of_offsets
        head = os.pread(fd, n + 4, sb.offset)
        if len(head) < n + 4 or struct.unpack_from("<I", head, n)[0] != _lookup3(head[:n]):
            return "its HDF5 superblock's checksum is wrong: the file is damaged"
    return ""


def _superblock_eoa(fd: int) -> int | None:
    """End-of-allocation address of an HDF5 file, from its last flush (None: not an HDF5 file)."""
    sb = read_superblock(fd)
    return None if sb is None else sb.end_of_file


_MIX = ((0, 2, 1, 4), (1, 0, 2, 6), (2, 1, 0, 8), (0, 2, 1, 16), (1, 0, 2, 19), (2, 1, 0, 4))
_FINAL = ((2, 1, 14), (0, 2, 11), (1, 0, 25), (2, 1, 16), (0, 2, 4), (1, 0, 14), (2, 1, 24))


def _lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 ``hashlittle``: HDF5's metadata checksum (``H5_checksum_lookup3``)."""
    mask = 0xFFFFFFFF

    def rot(x: int, k: int) -> int:
        return ((x << k) | (x >> (32 - k))) & mask

    def add(v: list[int], block: bytes) -> None:
        for i in range(3):
            v[i] = (v[i] + int.from_bytes(block[4 * i:4 * i + 4], "little")) & mask

    n = len(data)
    v = [(0xDEADBEEF + n + initval) & mask] * 3  # a, b, c
    k = 0
    while n - k > 12:
        add(v, data[k:k + 12])
        for x, y, z, r in _MIX:  # v[x] -= v[y]; v[x] ^= rot(v[y], r); v[y] += v[z]
            v[x] = ((v[x] - v[y]) & mask) ^ rot(v[y], r)
            v[y] = (v[y] + v[z]) & mask
        k += 12
    if n - k == 0:
        return v[2]
    add(v, data[k:] + bytes(12 - (n - k)))
    for x, y, r in _FINAL:  # v[x] ^= v[y]; v[x] -= rot(v[y], r)
        v[x] = ((v[x] ^ v[y]) - rot(v[y], r)) & mask
    return v[2]


def clear_write_flag(path: str | os.PathLike) -> bool:
    """Clear the "open for writing" flag a killed recorder leaves, as ``h5clear -s`` does.

    Afterwards any HDF5 tool opens the file (``h5py.File(path, "r")``), with every frame up to the
    recorder's last flush; ``complete`` stays False. The disk space the recorder had reserved beyond
    its last flush is given back. Only for a file no process is writing.

    Returns
    -------
    bool : True if the flag was set and is now cleared, False if it was clear already.

    Raises
    ------
    RecordingError
        No such file, or not an HDF5 file with a version 2 or 3 superblock (what the recorder writes).
    """
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError as exc:
        raise RecordingError(f"recording {path}: can't be opened for repair ({exc.strerror})") from exc
    try:
        head = os.pread(fd, 48, 0)
        if len(head) < 48 or head[:8] != b"\x89HDF\r\n\x1a\n" or head[8] not in (2, 3) or head[9] != 8:
            raise RecordingFormatError(f"recording {path}: not an HDF5 file with a version 2/3 superblock")
        if struct.unpack_from("<I", head, 44)[0] != _lookup3(head[:44]):
            raise RecordingFormatError(f"recording {path}: its superblock checksum is wrong; not repairing it")
        truncation = _truncation(fd)
        if truncation is not None:
            raise RecordingError(f"recording {path}: {_truncated_text(*truncation)}; clearing its write flag would "
                                 "not make it whole: use repair_recording (rig recording repair)")
        if head[11] == 0:
            return False
        fixed = head[:11] + b"\x00" + head[12:44]
        os.pwrite(fd, fixed + struct.pack("<I", _lookup3(fixed)), 0)
        eoa = _superblock_eoa(fd)
        if eoa is not None and os.fstat(fd).st_size > eoa:
            os.ftruncate(fd, eoa)  # the space the recorder had reserved beyond its last flush
        os.fsync(fd)
        return True
    finally:
        os.close(fd)


def _truncation(fd: int) -> tuple[int, int] | None:
    """(size, end_of_file) of an HDF5 file shorter than its superblock says, else None."""
    sb = read_superblock(fd)
    size = os.fstat(fd).st_size
    if sb is None or size >= sb.end_of_file:
        return None
    return size, sb.end_of_file


def _truncated_text(size: int, end_of_file: int) -> str:
    return (f"truncated: the file has {size} of the {end_of_file} bytes its HDF5 superblock says it has "
            f"({end_of_file - size} missing)")


def check_not_truncated(path: str | os.PathLike) -> None:
    """Raise :class:`RecordingError` if the HDF5 file ``path`` is shorter than its superblock says.

    Reads only the superblock (no HDF5): cheap enough for a request handler. A file that isn't HDF5,
    or can't be read, passes; :meth:`Recording.open` tells what is wrong with it.
    """
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        truncation = _truncation(fd)
    finally:
        os.close(fd)
    if truncation is not None:
        raise RecordingError(f"recording {path}: {_truncated_text(*truncation)}; `rig recording repair {path}` "
                             "rewrites it with its whole frames")


class _PaddedFile:
    """A truncated HDF5 file as h5py's ``fileobj`` driver reads it: as long as its superblock says, zeros
    past the cut, and the open-for-writing flag cleared (in memory only) so that HDF5 opens it read-only.

    HDF5 then finds the metadata past the cut wrong at once (a checksum error) instead of retrying it as
    SWMR reading does; :class:`Recording` never reads raw data past the cut.
    """

    def __init__(self, path: Path, sb: Superblock):
        self._f = open(path, "rb")  # noqa: SIM115 (closed by close(), after h5py's file)
        self._size = os.fstat(self._f.fileno()).st_size
        self._length = sb.end_of_file
        self._patch = b""
        if sb.version in (2, 3) and sb.flags and sb.size_of_offsets == 8:
            head = os.pread(self._f.fileno(), 44, sb.offset)
            fixed = head[:11] + b"\x00" + head[12:44]
            self._patch_at = sb.offset
            self._patch = fixed + struct.pack("<I", _lookup3(fixed))
        self._pos = 0

    def seek(self, pos: int, whence: int = 0) -> int:
        self._pos = pos if whence == 0 else (self._pos + pos if whence == 1 else self._length + pos)
        return self._pos

    def tell(self) -> int:
        return self._pos

    def readinto(self, buffer) -> int:
        view = memoryview(buffer).cast("B")
        n = max(0, min(len(view), self._length - self._pos))
        have = max(0, min(n, self._size - self._pos))
        got = os.preadv(self._f.fileno(), [view[:have]], self._pos) if have else 0
        view[got:n] = bytes(n - got)
        if self._patch and self._pos < self._patch_at + len(self._patch) and self._pos + n > self._patch_at:
            a, b = max(self._pos, self._patch_at), min(self._pos + n, self._patch_at + len(self._patch))
            view[a - self._pos:b - self._pos] = self._patch[a - self._patch_at:b - self._patch_at]
        self._pos += n
        return n

    def read(self, n: int = -1) -> bytes:
        n = self._length - self._pos if n is None or n < 0 else n
        buffer = bytearray(max(0, n))
        return bytes(buffer[:self.readinto(buffer)])

    def write(self, data) -> int:
        raise OSError(errno.EROFS, "a truncated recording is read-only")

    def truncate(self, size: int | None = None) -> int:
        raise OSError(errno.EROFS, "a truncated recording is read-only")

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self._f.close()
