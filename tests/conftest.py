"""Shared fixtures.

``shared_data`` is ../shared/data relative to the repository root. Tests that use it FAIL
(never skip) when it is missing: a run that silently skipped the real-data checks would
look green without testing anything.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
EXAMPLE_PAIR = REPO_ROOT / "examples" / "pair"


@pytest.fixture(scope="session", autouse=True)
def _private_cache_dir(tmp_path_factory) -> None:
    """vsmatch's user cache (optimised ONNX graphs) in a temporary folder, never ~/.cache:
    set for this process and inherited by the CLI subprocesses."""
    if "VSMATCH_CACHE_DIR" not in os.environ:
        os.environ["VSMATCH_CACHE_DIR"] = str(tmp_path_factory.mktemp("vsmatch-cache"))


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path to ../shared/data; fails the test with a clear message when it is absent."""
    if not (SHARED_DATA.is_dir() and any(SHARED_DATA.iterdir())):
        pytest.fail(
            f"real test data not found at {SHARED_DATA}: these tests need the shared data "
            "folder next to the repository (../shared/data)",
            pytrace=False,
        )
    return SHARED_DATA


@pytest.fixture(scope="session")
def example_pair() -> Path:
    """examples/pair (committed; regenerate with examples/make_example.py)."""
    for name in ("image0.png", "image1.png", "K.txt", "pose_gt.txt"):
        if not (EXAMPLE_PAIR / name).is_file():
            pytest.fail(f"example pair file missing: {EXAMPLE_PAIR / name}", pytrace=False)
    return EXAMPLE_PAIR


def read_gt_pair(folder: Path, index: int) -> dict:
    """Line ``index`` (0-based, comments skipped) of folder/pairs_gt.txt as paths and arrays."""
    lines = [ln for ln in (folder / "pairs_gt.txt").read_text().splitlines()
             if ln.strip() and not ln.lstrip().startswith("#")]
    tok = lines[index].split()
    v = np.array([float(x) for x in tok[4:]])
    return {
        "image0": folder / tok[0], "image1": folder / tok[1],
        "K0": v[0:9].reshape(3, 3), "K1": v[9:18].reshape(3, 3), "T": v[18:34].reshape(4, 4),
    }


def sigint_as_at_a_terminal() -> None:
    """``preexec_fn`` for a child that a test sends SIGINT: its SIGINT at the default action, as
    a program started from a terminal has it. A test run started in the background by a
    non-interactive shell (``pytest &`` in a script) has SIGINT ignored, which children
    inherit, and Python then never raises KeyboardInterrupt."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run_cli(*args: str, cwd: Path | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    """``python -m vsmatch.cli ARGS`` in a subprocess (the same app as the console script)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run(
        [sys.executable, "-m", "vsmatch.cli", *map(str, args)],
        cwd=str(cwd or REPO_ROOT), env=env, capture_output=True, text=True, timeout=timeout,
    )


_CASES_IN_ONE_PROCESS = r"""
import sys
from vsmatch.cli import main
for args in sys.argv[1:]:
    try:
        main(args.split("|"), prog_name="vsmatch")
    except SystemExit as exc:
        print(exc.code, "torch" in sys.modules, "onnxruntime" in sys.modules, flush=True)
"""


def run_cli_cases(cases: list[list[str]]) -> subprocess.CompletedProcess:
    """Each argument list through ``vsmatch.cli.main`` in turn, in one fresh interpreter; its
    stdout has a line per case: the exit code, whether torch and whether onnxruntime were
    imported by then (for errors that must come before anything heavy loads)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-c", _CASES_IN_ONE_PROCESS, *("|".join(map(str, c)) for c in cases)],
                          cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=120)


def network_input(folder: Path, index: int, side_inputs: tuple[str, ...] = ()):
    """The network input of a real pair (SIFT NN matches, K-normalised) as the pipeline builds
    it: x (1, N, 4 + k) float32 (coordinates, then the k ``side_inputs`` columns of
    ``vsmatch.side``) and the two (1, 3, 120, 160) images."""
    from vsmatch.camera import as_camera, normalize_points
    from vsmatch.features import FeatureCache, match_nn
    from vsmatch.side import side_array

    p = read_gt_pair(folder, index)
    cache = FeatureCache()
    f0, f1 = cache.get(p["image0"]), cache.get(p["image1"])
    nn = match_nn(f0.features, f1.features)
    m = nn.matches
    x0 = normalize_points(f0.features.keypoints[m[:, 0]].astype(np.float64), as_camera(p["K0"]))
    x1 = normalize_points(f1.features.keypoints[m[:, 1]].astype(np.float64), as_camera(p["K1"]))
    x = np.concatenate([x0, x1], 1).astype(np.float32)
    if side_inputs:
        x = np.concatenate([x, side_array(side_inputs, nn.ratios, nn.mutual, len(m))], 1)
    return x[None], f0.model_image[None], f1.model_image[None]


def prune(pruner, x: np.ndarray, img0: np.ndarray, img1: np.ndarray):
    """``pruner`` on one pair from :func:`network_input` (batch dimension dropped; the side
    columns passed as ``side`` when the pruner's weights take them)."""
    return pruner(x[0, :, :4], img0[0], img1[0], side=x[0, :, 4:] if pruner.side_inputs else None)
