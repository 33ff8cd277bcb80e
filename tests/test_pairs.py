"""The SuperGlue pairs reader: both line shapes, comments, bad lines, the shared folders."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vsmatch.pairs import PairInfo, parse_pair_line, read_distortion_header, read_pairs
from vsmatch.errors import InputError, VsmatchError

K = "500 0 320 0 510 240 0 0 1"
T = "0 -1 0 0.5  1 0 0 -0.2  0 0 1 0.1  0 0 0 1"


def test_full_line_parses_K_and_T(tmp_path: Path) -> None:
    p = tmp_path / "pairs.txt"
    p.write_text(f"# header\n\na.png b.png 0 1 {K} {K} {T}  # trailing comment\nc.png d.png\n")
    pairs = read_pairs(p)
    assert len(pairs) == 2
    a = pairs[0]
    assert (a.name0, a.name1, a.rot0, a.rot1) == ("a.png", "b.png", 0, 1)
    assert a.has_gt
    np.testing.assert_array_equal(a.K0, [[500, 0, 320], [0, 510, 240], [0, 0, 1]])
    np.testing.assert_array_equal(a.R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_array_equal(a.t, [0.5, -0.2, 0.1])
    b = pairs[1]
    assert b == PairInfo("c.png", "d.png") and not b.has_gt
    with pytest.raises(InputError):
        _ = b.R


@pytest.mark.parametrize(
    "line, words",
    [
        ("a b 0", "expected 2 or 38"),
        (f"a b 0 0 {K} {K} {T} 7", "expected 2 or 38"),
        (f"a b x 0 {K} {K} {T}", "not an integer"),
        (f"a b 5 0 {K} {K} {T}", "not one of"),
        (f"a b 0 0 {K.replace('500', 'abc')} {K} {T}", "non-numeric"),
        (f"a b 0 0 {K.replace('500', 'nan')} {K} {T}", "NaN"),
        (f"a b 0 0 {K.replace('500', '-5')} {K} {T}", "K0 is not a pinhole"),
        (f"a b 0 0 {K} {K} {T.replace('0 -1 0', '2 -1 0')}", "not a rigid"),
    ],
)
def test_bad_lines_raise_one_line_input_errors(line: str, words: str) -> None:
    with pytest.raises(InputError) as info:
        parse_pair_line(line, where="f.txt:3")
    msg = str(info.value)
    assert words in msg and msg.startswith("f.txt:3") and "\n" not in msg
    assert isinstance(info.value, VsmatchError)


def test_missing_file_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        read_pairs(tmp_path / "nope.txt")


def test_distortion_header(tmp_path: Path) -> None:
    cams = tmp_path / "cameras.txt"
    cams.write_text(
        "# name w h\n# NOTE: images are DISTORTED: OpenCV k1=0.05 k2=-0.08 p1=-0.001 p2=0.0002; x\n"
        "img.jpg 10 10 1 1 5 5 1 0 0 0 1 0 0 0 1 0 0 0\n"
    )
    np.testing.assert_allclose(read_distortion_header(cams), [0.05, -0.08, -0.001, 0.0002])
    plain = tmp_path / "plain.txt"
    plain.write_text("# name w h fx fy cx cy\nimg.jpg 10 10 1 1 5 5\n")
    assert read_distortion_header(plain) is None
    assert read_distortion_header(tmp_path / "absent.txt") is None


@pytest.mark.parametrize(
    "folder, count", [("strecha", 154), ("kitti", 193), ("middlebury_dino", 149), ("fox_pseudo_gt", 396)]
)
def test_shared_folders_parse(shared_data: Path, folder: str, count: int) -> None:
    pairs = read_pairs(shared_data / folder / "pairs_gt.txt")
    assert len(pairs) == count
    assert all(p.has_gt for p in pairs)
    for p in pairs[:5]:
        assert (shared_data / folder / p.name0).is_file()
        assert abs(np.linalg.det(p.R) - 1.0) < 1e-4


def test_fox_has_distortion_others_do_not(shared_data: Path) -> None:
    fox = read_distortion_header(shared_data / "fox_pseudo_gt" / "cameras.txt")
    assert fox is not None and fox.shape == (4,) and abs(fox[0] - 0.0578421) < 1e-9
    assert read_distortion_header(shared_data / "middlebury_dino" / "cameras.txt") is None
