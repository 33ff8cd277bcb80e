"""Test fixture writer: JPEG bytes with an EXIF block from a known focal length (Pillow)."""
from __future__ import annotations

from PIL import Image
from PIL.ExifTags import IFD, Base


def jpeg_with_exif(jpeg: bytes, focal_35mm: int | None = None, make: str | None = None,
                   model: str | None = None, extra: dict[int, object] | None = None,
                   orientation: int | None = None) -> bytes:
    """The JPEG bytes with an EXIF APP1 segment put in after SOI, pixels untouched.

    ``extra`` maps EXIF sub-IFD tags to values. An existing EXIF segment stays after the new one
    (readers take the first).
    """
    if jpeg[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG (no SOI marker)")
    exif = Image.Exif()
    if make:
        exif[Base.Make] = make
    if model:
        exif[Base.Model] = model
    if orientation is not None:
        exif[Base.Orientation] = int(orientation)
    sub = exif.get_ifd(IFD.Exif)
    if focal_35mm is not None:
        sub[Base.FocalLengthIn35mmFilm] = int(focal_35mm)
    for tag, value in (extra or {}).items():
        sub[tag] = value
    payload = exif.tobytes()
    if len(payload) + 2 > 0xFFFF:
        raise ValueError("EXIF block too large for one APP1 segment")
    return jpeg[:2] + b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload + jpeg[2:]
