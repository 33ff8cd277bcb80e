"""Intrinsics per image name (``batch --cameras``, ``eval --cameras``): the per-image table of
``../shared/data/*/cameras.txt``, a COLMAP ``cameras.txt`` with its ``images.txt``, or any
single-camera file of :mod:`vsmatch.camera.formats` for every image."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from vsmatch.camera.formats import (_is_colmap, _numbers, _parse_colmap, _read_lines, _read_text, _sniff,
                                    load_camera)
from vsmatch.camera.types import Camera, make_K
from vsmatch.errors import IntrinsicsError
from vsmatch.pairs import read_distortion_header


@dataclass
class CameraTable:
    """Intrinsics of many images, looked up by image name (``load_camera_table``).

    by_name maps an image name (as written in the file) to its Camera; ``default`` serves every
    image when the file holds a single camera.
    """

    by_name: dict[str, Camera]
    default: Camera | None = None
    source: str = ""

    def get(self, name: str) -> Camera:
        """The camera of image ``name``: exact name, else a unique file-name match, else default.

        The file-name fallback lets ``images/0001.jpg`` in a dataset's file serve ``0001.jpg``
        of a batch over that ``images`` folder.
        """
        cam = self.by_name.get(name)
        if cam is not None:
            return cam
        base = Path(name).name
        hits = [c for n, c in self.by_name.items() if Path(n).name == base]
        if len(hits) == 1:
            return hits[0]
        if self.default is not None:
            return self.default
        if len(hits) > 1:
            raise IntrinsicsError(f"{self.source}: several images are named {base}; use full names")
        raise IntrinsicsError(f"{self.source} has no intrinsics for image {name}")


def _parse_image_table(lines: list[str], where: str) -> dict[str, Camera]:
    """``name width height fx fy cx cy [R_w2c(9) t_w2c(3) ...]`` per line (../shared/data)."""
    cams: dict[str, Camera] = {}
    for line in lines:
        toks = line.split()
        if len(toks) < 7:
            raise IntrinsicsError(f"{where}: expected 'name width height fx fy cx cy', got {line!r}")
        nums = _numbers(" ".join(toks[1:7]), where)
        if len(nums) != 6:  # "1,5" is two numbers to _numbers: not this format
            raise IntrinsicsError(f"{where}: expected 'name width height fx fy cx cy', got {line!r}")
        w, h, fx, fy, cx, cy = nums
        try:
            cams[toks[0]] = Camera(make_K(fx, fy, cx, cy), None, int(w), int(h))
        except IntrinsicsError as exc:
            raise IntrinsicsError(f"{where}: image {toks[0]}: {exc}") from None
    return cams


def _colmap_image_cameras(images_txt: Path) -> dict[str, str]:
    """COLMAP images.txt -> {image name: camera id}.

    Records are two lines (``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``, then the 2-D
    points, possibly empty), so only ``#`` lines are dropped before pairing them up.
    """
    try:
        raw = images_txt.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise IntrinsicsError(f"cannot read {images_txt}: {exc}") from None
    rows = [ln for ln in raw if not ln.lstrip().startswith("#")]
    out: dict[str, str] = {}
    for k in range(0, len(rows), 2):
        toks = rows[k].split()
        if not toks:
            continue
        if len(toks) < 10:
            raise IntrinsicsError(f"{images_txt}: bad image line {rows[k]!r}")
        out[" ".join(toks[9:])] = toks[8]
    return out


def load_camera_table(path: str | os.PathLike) -> CameraTable:
    """Intrinsics per image name from one file.

    * the per-image format of ``../shared/data/*/cameras.txt``: ``name width height fx fy cx cy
      ...`` (the rest of the line, the world pose, is ignored), with the folder-wide OpenCV
      distortion its ``#`` header may note (``k1=.. k2=.. p1=.. p2=..``);
    * a COLMAP ``cameras.txt``: one camera serves every image; several need the ``images.txt``
      next to it, which says which camera each image name uses;
    * any single-camera file ``load_camera`` reads (3×3, ``fx fy cx cy``, 3×4, KITTI, OpenCV,
      ROS): for every image.
    """
    p = Path(path)
    where = str(p)
    if p.is_file() and _sniff(_read_text(p, "cameras")) in ("opencv", "json", "yaml", "kitti"):
        return CameraTable({}, load_camera(p), where)  # one camera (KITTI: P0) for every image
    lines = _read_lines(p, "cameras")
    first = lines[0].split()
    if _is_colmap(lines):
        cams = _parse_colmap(lines, where)
        if len(cams) == 1:
            return CameraTable({}, next(iter(cams.values())), where)
        images_txt = p.with_name("images.txt")
        if not images_txt.is_file():
            raise IntrinsicsError(
                f"{where} has {len(cams)} cameras: the images.txt next to it is needed to know "
                "which image uses which"
            )
        by_name: dict[str, Camera] = {}
        for name, cam_id in _colmap_image_cameras(images_txt).items():
            if cam_id not in cams:
                raise IntrinsicsError(f"{images_txt}: image {name} uses unknown camera {cam_id}")
            by_name[name] = cams[cam_id]
        return CameraTable(by_name, None, where)
    try:
        float(first[0])
        numeric_first = True
    except ValueError:
        numeric_first = False
    if numeric_first:
        return CameraTable({}, load_camera(p), where)
    table = _parse_image_table(lines, where)
    dist = read_distortion_header(p)
    if dist is not None:
        table = {n: Camera(c.K, dist, c.width, c.height) for n, c in table.items()}
    return CameraTable(table, None, where)
