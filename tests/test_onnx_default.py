"""ONNX parity on the shipped default weights (vsmatch/weights/vsformer_default.safetensors).

Skipped only while the file does not exist (it is being trained); once it is in the checkout
(on disk or tracked by git) every test here runs and fails if parity breaks.  Trained weights
separate their scores better than random ones, so beyond the export's own standard
(``vsmatch.export.compare``: decisions within float32 margins, outputs within 1e-3 with the
decisions replayed) the kept sets must nearly coincide, and ``vsmatch pair`` must give the same
pose (within 0.1 degree) with both backends on a real pair.

``VSMATCH_ONNX_TEST_WEIGHTS=FILE`` runs the same checks on another weights file (a candidate
before it ships).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import REPO_ROOT, network_input, read_gt_pair, run_cli
from vsmatch.errors import VsmatchError
from vsmatch.export import compare, sample_input
from vsmatch.model import DEFAULT_WEIGHTS

FIXTURES = REPO_ROOT.parent / "shared" / "fixtures" / "official"


def _weights() -> Path | None:
    override = os.environ.get("VSMATCH_ONNX_TEST_WEIGHTS")
    if override:
        return Path(override)
    tracked = subprocess.run(["git", "ls-files", "--error-unmatch", str(DEFAULT_WEIGHTS)], cwd=REPO_ROOT,
                             capture_output=True).returncode == 0
    return DEFAULT_WEIGHTS if (DEFAULT_WEIGHTS.exists() or tracked) else None


WEIGHTS = _weights()
# slow: one more full export (about 2 minutes on 2 cores); the default run exports the converted
# official checkpoint in tests/test_onnx_export.py.  `pytest -m slow` runs these.
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(WEIGHTS is None, reason=f"{DEFAULT_WEIGHTS} does not exist yet")]


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> SimpleNamespace:
    from vsmatch.export import export_onnx
    from vsmatch.model import load
    from vsmatch.runtime.onnx_backend import OnnxPruner

    d = tmp_path_factory.mktemp("onnx_default")
    # A snapshot: training may replace the shipped file while these tests run, and the graph
    # and the PyTorch reference must hold the same weights.
    weights = d / "weights.safetensors"
    shutil.copyfile(WEIGHTS, weights)
    out = d / "vsformer.onnx"
    rep = export_onnx(weights, out, check_sizes=(2000, 1500))  # raises if its own check fails
    return SimpleNamespace(onnx=out, report=rep, weights=str(weights), net=load(weights),
                           pruner=OnnxPruner(out))


def _strict(chk) -> None:
    assert chk.passed, chk.failures
    assert chk.replay_scores_max_diff <= 1e-3 and chk.replay_E_max_diff <= 1e-3
    assert chk.kept_overlap >= 0.98 * chk.kept, (chk.kept_overlap, chk.kept, chk.decisions_identical)
    if chk.all_decisions_identical:
        assert chk.kept_identical
        assert chk.scores_max_diff <= 1e-3 and chk.E_max_diff <= 1e-3


def test_export_check_passed(exported) -> None:
    rep = exported.report
    assert [c.n for c in rep.checks] == [2000, 1500] and all(c.passed for c in rep.checks)
    assert [(c.pruned1, c.kept) for c in rep.checks] == [(1000, 500), (750, 375)]
    for c in rep.checks:
        _strict(c)
    assert rep.size_bytes == exported.onnx.stat().st_size > 1_000_000


@pytest.mark.parametrize("n", [517, 64])  # 2000 and 1500: the export's own check above
def test_parity_synthetic(exported, n: int) -> None:
    x, i0, i1 = sample_input(n, seed=11, side_inputs=exported.pruner.side_inputs)
    _strict(compare(exported.pruner.run_graph(x, i0, i1), exported.net, x, i0, i1))


@pytest.mark.parametrize("name,rows", [("caseA", None), ("caseA", 1500), ("caseC", None), ("caseC", 64)])
def test_parity_fixture_inputs(exported, name: str, rows: int | None) -> None:
    z = np.load(FIXTURES / "official_reference_outputs.npz", allow_pickle=False)
    x = np.ascontiguousarray(z[f"{name}_x"][:1, 0, :rows])
    if exported.pruner.side_inputs:  # the fixture's rows with side columns drawn as sample_input's
        n = x.shape[1]
        side = sample_input(n, seed=12, side_inputs=exported.pruner.side_inputs)[0][:, :, 4:]
        x = np.ascontiguousarray(np.concatenate([x, side], axis=2))
    i0, i1 = (np.ascontiguousarray(z[f"{name}_img{k}"][:1, 0]) for k in (1, 2))
    _strict(compare(exported.pruner.run_graph(x, i0, i1), exported.net, x, i0, i1))


class _Recorder:
    """A pruner that remembers its last output (to see the two backends' decisions)."""

    def __init__(self, pruner) -> None:
        self.pruner, self.last = pruner, None
        self.side_inputs = pruner.side_inputs

    def __call__(self, *args, **kwargs):
        self.last = self.pruner(*args, **kwargs)
        return self.last


#: strecha pairs tried, in order, until two have equal kept sets in both backends
CANDIDATE_PAIRS = range(8)
METHODS = ("vsformer+magsac", "vsformer")


def test_cli_pair_same_pose_both_backends(exported, shared_data: Path, tmp_path: Path) -> None:
    """``vsmatch pair`` gives the same R, t (within 0.1 degree) with both backends.

    Equal poses need equal discrete decisions, and real SIFT input has exact ties: duplicate
    keypoints (one location, several orientations) make equal kNN distances and equal scores,
    which onnxruntime and PyTorch break differently (measured on strecha pairs 0-3: every kNN /
    pruning index list differed somewhere, all at zero float32 margin; kept sets equal on 2 of 4,
    499/500 on the others).  The pipeline hands the robust stage the kept set in input order,
    so equal sets give equal poses.  The real pairs are first run in-process through both
    pruners; on two pairs whose kept sets are equal both CLI runs must agree within 0.1 degree
    for both methods, and on every other pair tried the graph's decisions must be within
    PyTorch's float32 margins (:func:`vsmatch.export.compare`).
    """
    from vsmatch.geometry import rotation_error_deg, translation_error_deg
    from vsmatch.pipeline import TwoViewEstimator
    from vsmatch.runtime.torch_backend import TorchPruner

    rec_t, rec_o = _Recorder(TorchPruner(exported.net)), _Recorder(exported.pruner)
    est_t = TwoViewEstimator(method="vsformer", pruner=rec_t)
    est_o = TwoViewEstimator(method="vsformer", pruner=rec_o, cache=est_t.cache)
    identical, flipped = [], []
    for i in CANDIDATE_PAIRS:
        p = read_gt_pair(shared_data / "strecha", i)
        for est in (est_t, est_o):
            try:
                est.estimate(p["image0"], p["image1"], p["K0"], p["K1"])
            except VsmatchError:  # a pose failure after the pruner ran: its output is recorded
                pass
        a, b = rec_t.last, rec_o.last
        e = min(np.abs(a.E - b.E).max(), np.abs(a.E + b.E).max())
        same = np.array_equal(np.sort(a.kept), np.sort(b.kept)) and e < 1e-3
        (identical if same else flipped).append(i)
        if len(identical) == 2:
            break
    assert len(identical) == 2, f"kept sets differed on strecha pairs {flipped}: expected exact ties to be rare"

    for i in flipped:  # the differences must be float32 near-ties, nothing else
        x, i0, i1 = network_input(shared_data / "strecha", i, exported.net.config.side_inputs)
        chk = compare(exported.pruner.run_graph(x, i0, i1), exported.net, x, i0, i1)
        assert chk.passed, (i, chk.failures)

    for i in identical:
        p = read_gt_pair(shared_data / "strecha", i)
        d = tmp_path / f"pair{i}"
        d.mkdir()
        np.savetxt(d / "K0.txt", p["K0"])
        np.savetxt(d / "K1.txt", p["K1"])
        for method in METHODS:
            common = [p["image0"], p["image1"], "--K", d / "K0.txt", "--K2", d / "K1.txt",
                      "--method", method, "-q"]
            docs = {}
            for backend, extra in (("torch", ["--weights", exported.weights]),
                                   ("onnx", ["--onnx", exported.onnx])):
                out = d / f"{backend}-{method}.json"
                r = run_cli("pair", *common, "--backend", backend, *extra, "--json", out)
                docs[backend] = json.loads(out.read_text()) if r.returncode == 0 else r.stderr.strip()
            a, b = docs["torch"], docs["onnx"]
            if isinstance(a, str) or isinstance(b, str):  # a failure must be the same failure
                assert a == b, (i, method, a, b)
                continue
            dr = rotation_error_deg(np.array(a["R"]), np.array(b["R"]))
            dt = translation_error_deg(np.array(a["t"]), np.array(b["t"]))
            assert dr < 0.1 and dt < 0.1, (i, method, dr, dt)
            assert a["num_inliers"] == b["num_inliers"] or method == "vsformer", (i, method)
