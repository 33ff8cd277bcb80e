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

from conftest import REPO_ROOT, read_gt_pair, run_cli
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
pytestmark = pytest.mark.skipif(WEIGHTS is None, reason=f"{DEFAULT_WEIGHTS} does not exist yet")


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
    x, i0, i1 = sample_input(n, seed=11)
    _strict(compare(exported.pruner.run_graph(x, i0, i1), exported.net, x, i0, i1))


@pytest.mark.parametrize("name,rows", [("caseA", None), ("caseA", 1500), ("caseC", None), ("caseC", 64)])
def test_parity_fixture_inputs(exported, name: str, rows: int | None) -> None:
    z = np.load(FIXTURES / "official_reference_outputs.npz", allow_pickle=False)
    x = np.ascontiguousarray(z[f"{name}_x"][:1, 0, :rows])
    i0, i1 = (np.ascontiguousarray(z[f"{name}_img{k}"][:1, 0]) for k in (1, 2))
    _strict(compare(exported.pruner.run_graph(x, i0, i1), exported.net, x, i0, i1))


@pytest.mark.parametrize("method", ["vsformer+magsac", "vsformer"])
def test_cli_pair_same_pose_both_backends(exported, shared_data: Path, tmp_path: Path, method: str) -> None:
    from vsmatch.geometry import rotation_error_deg, translation_error_deg

    p = read_gt_pair(shared_data / "strecha", 0)
    np.savetxt(tmp_path / "K0.txt", p["K0"])
    np.savetxt(tmp_path / "K1.txt", p["K1"])
    common = [p["image0"], p["image1"], "--K", tmp_path / "K0.txt", "--K2", tmp_path / "K1.txt",
              "--method", method, "-q"]
    docs = {}
    for backend, extra in (("torch", ["--weights", exported.weights]), ("onnx", ["--onnx", exported.onnx])):
        out = tmp_path / f"{backend}.json"
        r = run_cli("pair", *common, "--backend", backend, *extra, "--json", out)
        assert r.returncode == 0, r.stderr[-2000:]
        docs[backend] = json.loads(out.read_text())
    a, b = docs["torch"], docs["onnx"]
    dr = rotation_error_deg(np.array(a["R"]), np.array(b["R"]))
    dt = translation_error_deg(np.array(a["t"]), np.array(b["t"]))
    assert dr < 0.1 and dt < 0.1, (dr, dt)
    assert np.abs(np.array(a["scores"]) - np.array(b["scores"])).max() < 1e-2
