"""The CLI's contract with a new user: one exit code for bad options, help texts that say what
an option does, `-q` that means quiet, and missing files reported before anything heavy loads."""
from __future__ import annotations

from pathlib import Path

import cv2
import pytest
from click.testing import CliRunner

from conftest import run_cli, run_cli_cases
from vsmatch.cli import main


def invoke(*args) -> tuple[int, str]:
    r = CliRunner().invoke(main, [str(a) for a in args])
    assert not isinstance(r.exception, Exception) or isinstance(r.exception, SystemExit), r.exception
    return r.exit_code, r.output


def test_every_bad_option_exits_2(example_pair: Path, tmp_path: Path) -> None:
    """docs/cli.md: a bad option value exits 2, whether click or vsmatch finds it."""
    e = example_pair
    i0, i1, K = e / "image0.png", e / "image1.png", e / "K.txt"
    cases = [
        ("pair", i0, i1, "--K", K, "--method", "bogus"),
        ("pair", i0, i1, "--K", K, "--method", "ratio+bogus"),
        ("pair", i0, i1, "--K", K, "--backend", "foo"),
        ("pair", i0, i1, "--K", K, "--threshold", "0"),
        ("pair", i0, i1, "--K", K, "--backend", "onnx", "--onnx", tmp_path / "x.onnx",
         "--precision", "bf16"),
        ("batch", e, "--out", tmp_path / "b1", "--method", "bogus"),
        ("batch", e, "--out", tmp_path / "b2", "--workers", "0"),
        ("reconstruct", e, "--out", tmp_path / "r", "--method", "bogus"),
        ("eval", e / "pose_gt.txt", "--root", e, "--methods", "bogus"),
    ]
    for args in cases:
        code, out = invoke(*args)
        assert code == 2, (args, out)
    # a usage error is found before anything is created
    assert not (tmp_path / "b1").exists() and not (tmp_path / "r").exists()


def test_method_is_validated_case_insensitively_like_the_api(example_pair: Path) -> None:
    e = example_pair
    code, out = invoke("pair", e / "image0.png", e / "image1.png", "--K", e / "K.txt",
                       "--method", "MAGSAC", "-q")
    assert code == 0, out


def test_help_texts() -> None:
    import vsmatch
    from vsmatch.evaluate import DEFAULT_METHODS
    from vsmatch.pipeline import DEFAULT_METHOD, METHODS

    for cmd in ("pair", "batch", "reconstruct"):
        code, out = invoke(cmd, "--help")
        assert code == 0 and f"(default: {DEFAULT_METHOD})" in " ".join(out.split()), out
        assert "DEFAULT_METHOD" not in out
    code, out = invoke("pair", "--help")
    flat = " ".join(out.split())
    assert "--prob FLOAT Confidence of OpenCV's RANSAC" in flat, out
    assert "--max-iters INTEGER Iteration limit of OpenCV's RANSAC" in flat, out
    assert "Print nothing but errors" in flat
    code, out = invoke("train", "--help")
    assert code == 0 and "20% of --steps" in " ".join(out.split()) and "%%" not in out
    code, out = invoke("--help")
    assert code == 0 and "calibrated" not in out and "estimated from the pair" in " ".join(out.split())
    assert "130 interrupted" in " ".join(out.split())
    assert DEFAULT_METHOD in DEFAULT_METHODS
    assert vsmatch.RATIO_POSELIB == "ratio+poselib" and vsmatch.RATIO_POSELIB in METHODS
    assert "RATIO_POSELIB" in vsmatch.__all__


def test_pair_quiet_prints_nothing_but_errors(example_pair: Path, tmp_path: Path) -> None:
    """A warning (implausible EXIF focal length) is printed normally and not with -q."""
    from exif_writer import jpeg_with_exif

    imgs = []
    for name in ("image0", "image1"):
        ok, buf = cv2.imencode(".jpg", cv2.imread(str(example_pair / f"{name}.png")),
                               [cv2.IMWRITE_JPEG_QUALITY, 95])
        assert ok
        p = tmp_path / f"{name}.jpg"
        p.write_bytes(jpeg_with_exif(buf.tobytes(), focal_35mm=5000))
        imgs.append(p)
    loud = run_cli("pair", *imgs, "--method", "ratio+poselib")
    assert loud.returncode == 0 and "warning: " in loud.stderr and loud.stdout, loud.stderr
    quiet = run_cli("pair", *imgs, "--method", "ratio+poselib", "-q")
    assert quiet.returncode == 0 and quiet.stdout == "" and quiet.stderr == "", quiet.stderr


def test_missing_files_are_reported_before_the_network_loads(example_pair: Path,
                                                              tmp_path: Path) -> None:
    """A missing or empty image, --weights, --onnx or K: exit 2 with torch never imported (the checks
    used to wait for the model load: 5-6 s before the one line)."""
    e = example_pair
    i0, i1, K = str(e / "image0.png"), str(e / "image1.png"), str(e / "K.txt")
    missing = str(tmp_path / "missing")
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "folder.png").mkdir()
    cases = [
        ["pair", i0, missing + ".png", "--K", K],
        ["pair", i0, str(tmp_path / "empty.png"), "--K", K],
        ["pair", str(tmp_path / "folder.png"), i1, "--K", K],
        ["pair", missing + ".png", i1],
        ["pair", i0, i1, "--K", K, "--weights", missing + ".safetensors"],
        ["pair", i0, i1, "--K", K, "--backend", "onnx", "--onnx", missing + ".onnx"],
        ["pair", i0, i1, "--K", missing + ".txt"],
        ["batch", str(e), "--out", str(tmp_path / "b"), "--weights", missing + ".safetensors"],
        ["eval", str(e / "pose_gt.txt"), "--root", str(e), "--methods", "vsformer",
         "--weights", missing + ".pth"],
    ]
    proc = run_cli_cases(cases)
    lines = proc.stdout.split("\n")[:-1]
    assert lines == ["2 False False"] * len(cases), proc.stdout + proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(errors) == len(cases) and all(ln.startswith("error: ") for ln in errors), proc.stderr
    for needle, line in zip(("image not found", "image file is empty", "image path is not a file",
                             "image not found", "weights file not found",
                             "ONNX file not found", "intrinsics file not found",
                             "weights file not found", "weights file not found"), errors):
        assert needle in line, line
    assert not (tmp_path / "b").exists()


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc (a folder no file can be created in)")
def test_outputs_that_cannot_be_written_are_reported_first(example_pair: Path, tmp_path: Path) -> None:
    """An output no file can be created at: one line, exit 2, before the work (an ONNX export
    used to run for 90 s, a batch ran every pair, before failing on a temp file's name)."""
    e = example_pair
    i0, i1, K = str(e / "image0.png"), str(e / "image1.png"), str(e / "K.txt")
    (tmp_path / "file").write_text("x")
    cases = [
        ["export-onnx", "--out", "/proc/vsmatch.onnx"],
        ["pair", i0, i1, "--K", K, "--json", "/proc/pose.json"],
        ["eval", str(e / "pose_gt.txt"), "--root", str(e), "--methods", "ratio+poselib",
         "--json", "/proc/report.json"],
        ["batch", str(e), "--K", K, "--out", str(tmp_path / "b"), "--colmap", "/proc/db.db"],
        ["reconstruct", str(e), "--K", K, "--out", "/proc/model"],
        ["adapt", str(e), "--out", "/proc/adapted"],
        ["batch", str(e), "--K", K, "--out", str(tmp_path / "file" / "b")],
        ["dataset", "synth", "--out", "/proc/synth.h5", "--pairs", "2"],
        ["dataset", "build", str(e / "pose_gt.txt"), "--root", str(e), "--out", "/proc/real.h5"],
        ["train", "--data", str(e / "pose_gt.txt"), "--out", "/proc/run"],
    ]
    proc = run_cli_cases(cases)
    assert proc.stdout.split("\n")[:-1] == ["2 False False"] * len(cases), proc.stdout + proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(errors) == len(cases) and all(ln.startswith("error: ") for ln in errors), proc.stderr
    for needle, line in zip(("cannot write /proc/vsmatch.onnx", "cannot write /proc/pose.json",
                             "cannot write /proc/report.json", "cannot write /proc/db.db",
                             "cannot create /proc/model", "cannot create /proc/adapted",
                             "is not a folder", "cannot write /proc/synth.h5",
                             "cannot write /proc/real.h5", "cannot create /proc/run"), errors):
        assert needle in line, line
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize("backend_args", [["--device", "cuda", "--precision", "bf16"]])
def test_bf16_on_cuda_is_an_option_error(example_pair: Path, backend_args) -> None:
    e = example_pair
    code, out = invoke("pair", e / "image0.png", e / "image1.png", "--K", e / "K.txt", *backend_args)
    assert code == 2, out
