"""Writing a command's images: one numbered PNG per image, in order."""

from __future__ import annotations

from pathlib import Path

__all__ = ["write_numbered_pngs"]


def write_numbered_pngs(images, folder: str | Path, flag: str, error: type[Exception]) -> Path:
    """Write ``images`` as ``00.png``, ``01.png``, ... into ``folder`` (made if missing); returns the folder.

    Parameters
    ----------
    images : sequence of (H, W) uint8 arrays (or (H, W, 3), BGR)
    folder : the folder
    flag : the command's option that named the folder, for the message
    error : the exception raised when a file can't be written (its message names ``flag`` and the file)
    """
    import cv2

    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    for k, image in enumerate(images):
        if not cv2.imwrite(str(out / f"{k:02d}.png"), image):
            raise error(f"{flag} {out}: could not write {k:02d}.png")
    return out
