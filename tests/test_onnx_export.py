"""ONNX export of a converted official random-weight checkpoint, and the onnx backend.

One export per module (``vsmatch export-onnx`` in a subprocess, about two minutes here); every
test reuses the graph.  Parity follows the export's own standard (``vsmatch.export.compare``):
with random weights the float32 margins of several decisions are tiny (FIXTURES.md: even the
official float32 code departs from float64 at iteration 2), so identical indices cannot be
demanded.  Instead each of the graph's kNN / pruning / ordering decisions must be one PyTorch
would make up to its own float32 error (measured against a float64 replay, per row), and with
those decisions replayed in PyTorch (eigh, the inference path) scores and E must agree within
1e-3.  Where all decisions happen to be identical, the plain outputs must agree too.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import REPO_ROOT, network_input, read_gt_pair, run_cli
from vsmatch.export import FORMAT, OUTPUT_NAMES, compare
from vsmatch.geometry import epipolar_distance
from vsmatch.runtime.onnx_backend import OnnxPruner

FIXTURES = REPO_ROOT.parent / "shared" / "fixtures" / "official"
#: (fixture case, rows taken) -> N = 2000, 1500, 517, 64
CASES = [("caseA", None), ("caseA", 1500), ("caseC", None), ("caseC", 64)]


def _fixture(name: str) -> Path:
    p = FIXTURES / name
    if not p.is_file():
        pytest.fail(f"official fixture missing: {p}", pytrace=False)
    return p


@pytest.fixture(scope="module")
def ref():
    return np.load(_fixture("official_reference_outputs.npz"), allow_pickle=False)


def _case(z, name: str, n: int | None):
    x = np.ascontiguousarray(z[f"{name}_x"][:1, 0, :n])
    return x, np.ascontiguousarray(z[f"{name}_img1"][:1, 0]), np.ascontiguousarray(z[f"{name}_img2"][:1, 0])


def _convert(src: Path, dst: Path) -> Path:
    from weights_tools.convert import convert_file

    convert_file(src, dst)
    return dst


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> SimpleNamespace:
    d = tmp_path_factory.mktemp("onnx_random")
    w = _convert(_fixture("official_format_random.pth"), d / "random.safetensors")
    out = d / "vsformer.onnx"
    r = run_cli("export-onnx", "--weights", w, "--out", out, "--check-sizes", "2000,1500")
    assert r.returncode == 0, r.stderr[-3000:]
    return SimpleNamespace(weights=w, onnx=out, stdout=r.stdout, dir=d)


@pytest.fixture(scope="module")
def net(exported):
    from vsmatch.model import load

    return load(exported.weights)


@pytest.fixture(scope="module")
def pruner(exported) -> OnnxPruner:
    return OnnxPruner(exported.onnx)


def test_cli_export_reports_size_and_differences(exported) -> None:
    out = " ".join(exported.stdout.split())
    size = exported.onnx.stat().st_size
    assert f"({size:,} bytes)" in out and "MiB" in out
    assert "1000->500" in out and "750->375" in out  # checked at N = 2000 and 1500
    assert "replayed" in out and "check passed" in out
    assert sorted(p.name for p in exported.dir.iterdir()) == ["random.safetensors", "vsformer.onnx"]


def test_graph_is_one_standard_file(exported) -> None:
    import onnx

    onnx.checker.check_model(str(exported.onnx), full_check=True)
    m = onnx.load(str(exported.onnx), load_external_data=False)
    assert [(o.domain, o.version) for o in m.opset_import] == [("", 18)]
    assert {nd.domain for nd in m.graph.node} == {""}, "custom operators in the graph"
    assert not any(i.data_location == onnx.TensorProto.EXTERNAL for i in m.graph.initializer)
    dims = {i.name: [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim] for i in m.graph.input}
    assert dims == {"x": [1, "N", 4], "image0": [1, 3, 120, 160], "image1": [1, 3, 120, 160]}
    assert [o.name for o in m.graph.output] == list(OUTPUT_NAMES)
    meta = {p.key: p.value for p in m.metadata_props}
    assert meta["vsmatch_format"] == FORMAT and meta["variant"] == "default"
    assert meta["weights"] == str(exported.weights) and len(meta["weights_sha256"]) == 64
    assert not any(nd.metadata_props for nd in m.graph.node)  # no stack traces / local paths


@pytest.mark.parametrize("name,rows", CASES, ids=lambda v: str(v))
def test_parity_with_pytorch(pruner, net, ref, name: str, rows: int | None) -> None:
    x, i0, i1 = _case(ref, name, rows)
    n = x.shape[1]
    g = pruner.run_graph(x, i0, i1)
    chk = compare(g, net, x, i0, i1)
    summary = (f"N={n}: decisions identical {chk.decisions_identical}, kept overlap "
               f"{chk.kept_overlap}/{chk.kept}, replayed |dscore| {chk.replay_scores_max_diff:.1e} "
               f"|dE| {chk.replay_E_max_diff:.1e}, margin ratios {chk.decision_margin_ratio}")
    print(summary)
    assert chk.passed, "; ".join(chk.failures) + " | " + summary
    assert (chk.pruned1, chk.kept) == (n // 2, n // 2 // 2)
    assert chk.replay_scores_max_diff <= 1e-3 and chk.replay_E_max_diff <= 1e-3
    # The sets: near-ties swap order far more often than membership.
    assert chk.kept_overlap >= 0.9 * chk.kept, summary
    if chk.all_decisions_identical:
        assert chk.kept_identical
        assert chk.scores_max_diff <= 1e-3 and chk.E_max_diff <= 1e-3, summary


def test_pruning_sizes_follow_n(pruner, ref) -> None:
    """Traced at N = 2000, run at other N: N // 2 then N // 4, nothing frozen at 1000 / 500."""
    x, i0, i1 = _case(ref, "caseA", None)
    for n in (1500, 1999, 1001, 333, 16):
        g = pruner.run_graph(x[:, :n], i0, i1)
        assert len(g["idx_prune1"]) == n // 2 and len(g["kept"]) == n // 2 // 2, n
        assert g["scores"].shape == (n,) and g["epi"].shape == (n,) and g["knn_it1"].shape == (n, 9)
        assert g["knn_it2"].shape == (n // 2, 6) and g["E"].shape == (3, 3)
        assert len(np.unique(g["kept"])) == len(g["kept"]) and g["kept"].max() < n


def test_onnx_pruner_output(pruner, ref) -> None:
    x, i0, i1 = _case(ref, "caseC", None)
    out = pruner(x[0], i0[0], i1[0])
    g = pruner.run_graph(x, i0, i1)
    assert out.scores.dtype == np.float32 and out.scores.shape == (517,)
    assert out.E.dtype == np.float64 and out.E.shape == (3, 3)
    assert out.kept.dtype == np.int64 and out.kept.shape == (129,)
    assert out.epi.dtype == np.float64 and out.epi.shape == (517,)
    np.testing.assert_array_equal(out.scores, g["scores"])
    np.testing.assert_array_equal(out.kept, g["kept"])
    assert np.all(np.diff(out.scores[out.kept]) <= 0), "kept must be by decreasing score"
    assert np.all((out.scores >= 0) & (out.scores <= 1))
    np.testing.assert_allclose(out.epi, epipolar_distance(x[0, :, :2], x[0, :, 2:], out.E), rtol=1e-12)
    # the graph's own float32 epi agrees with the float64 recomputation
    big = out.epi > 1e-6
    np.testing.assert_allclose(g["epi"][big], out.epi[big], rtol=1e-3)
    assert pruner.info["variant"] == "default" and pruner.min_points == 16


def test_real_pair_parity(pruner, net, shared_data: Path) -> None:
    """SIFT NN matches of a real pair (with duplicate correspondences, i.e. exact ties)."""
    x, i0, i1 = network_input(shared_data / "strecha", 0)
    chk = compare(pruner.run_graph(x, i0, i1), net, x, i0, i1)
    assert chk.passed, chk.failures
    assert chk.kept_overlap >= 0.9 * chk.kept


_NO_TORCH = textwrap.dedent('''
    import importlib.abc, json, sys

    class NoTorch(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ImportError(f"test: importing {name} is blocked")
            return None

    sys.meta_path.insert(0, NoTorch())
    try:
        import torch  # noqa: F401
        raise SystemExit("the torch blocker does not work")
    except ImportError:
        pass
    args = json.loads(sys.argv[1])
    import numpy as np
    import vsmatch
    from vsmatch.pipeline import TwoViewEstimator

    est = TwoViewEstimator(method="vsformer+magsac", backend="onnx", onnx=args["onnx"])
    r = est.estimate(args["image0"], args["image1"], np.array(args["K0"]), np.array(args["K1"]))
    from vsmatch.cli import main

    rc = main(["pair", args["image0"], args["image1"], "--K", args["k0"], "--K2", args["k1"],
               "--method", "vsformer", "--backend", "onnx", "--onnx", args["onnx"],
               "--json", args["json"], "-q"], standalone_mode=False)
    if rc:
        raise SystemExit(f"vsmatch pair exited with {rc}")
    print(json.dumps({"api_inliers": int(r.num_inliers), "api_matches": int(r.num_matches),
                      "torch_loaded": sorted(m for m in sys.modules if m.split(".")[0] == "torch")}))
''')


def test_onnx_backend_runs_without_torch(exported, shared_data: Path, tmp_path: Path) -> None:
    """The whole flow (API and CLI pair) with the torch import blocked."""
    p = read_gt_pair(shared_data / "strecha", 0)
    np.savetxt(tmp_path / "K0.txt", p["K0"])
    np.savetxt(tmp_path / "K1.txt", p["K1"])
    script = tmp_path / "no_torch.py"
    script.write_text(_NO_TORCH)
    args = {"onnx": str(exported.onnx), "image0": str(p["image0"]), "image1": str(p["image1"]),
            "K0": p["K0"].tolist(), "K1": p["K1"].tolist(), "k0": str(tmp_path / "K0.txt"),
            "k1": str(tmp_path / "K1.txt"), "json": str(tmp_path / "pair.json")}
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    r = subprocess.run([sys.executable, str(script), json.dumps(args)], cwd=str(REPO_ROOT),
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["torch_loaded"] == []
    assert res["api_matches"] > 100 and res["api_inliers"] >= 5
    doc = json.loads((tmp_path / "pair.json").read_text())
    assert doc["method"] == "vsformer" and np.asarray(doc["R"]).shape == (3, 3)
    assert len(doc["scores"]) == doc["num_matches"]


@pytest.mark.slow
def test_light_variant_parity(tmp_path: Path, ref) -> None:
    """The light variant (VSFusion = one cross-attention) exports and matches too."""
    from vsmatch.export import export_onnx
    from vsmatch.model import load

    w = _convert(_fixture("official_format_random_light.pth"), tmp_path / "light.safetensors")
    rep = export_onnx(w, tmp_path / "light.onnx", check_sizes=(517,))
    assert rep.variant == "light" and rep.checks[0].passed
    pr, net = OnnxPruner(tmp_path / "light.onnx"), load(w)
    for name, rows in CASES:
        x, i0, i1 = _case(ref, name, rows)
        chk = compare(pr.run_graph(x, i0, i1), net, x, i0, i1)
        assert chk.passed, chk.failures


def test_optimised_graph_cache(exported, ref, tmp_path: Path, monkeypatch) -> None:
    """The first session stores onnxruntime's optimised graph, the next loads it (same
    outputs); a damaged cache file is replaced; an empty VSMATCH_CACHE_DIR or a cache that
    cannot be written means no cache, and the graph still loads."""
    from vsmatch.runtime.onnx_backend import OnnxPruner, optimised_graph_dir

    monkeypatch.setenv("VSMATCH_CACHE_DIR", str(tmp_path / "c"))
    assert optimised_graph_dir() == tmp_path / "c" / "onnx"
    x, i0, i1 = _case(ref, "caseA", None)
    first = OnnxPruner(exported.onnx)
    stored = list((tmp_path / "c" / "onnx").iterdir())
    assert not first.optimised_from_cache and len(stored) == 1 and stored[0].suffix == ".onnx"
    second = OnnxPruner(exported.onnx)
    assert second.optimised_from_cache and second.metadata == first.metadata
    a, b = first.run_graph(x, i0, i1), second.run_graph(x, i0, i1)
    for name in ("scores", "E", "kept"):
        np.testing.assert_array_equal(a[name], b[name])
    stored[0].write_bytes(b"\x08\x07 not a graph")  # damaged: optimised again, file replaced
    third = OnnxPruner(exported.onnx)
    assert not third.optimised_from_cache and OnnxPruner(exported.onnx).optimised_from_cache
    assert [p.name for p in (tmp_path / "c" / "onnx").iterdir()] == [stored[0].name]
    monkeypatch.setenv("VSMATCH_CACHE_DIR", "")
    assert optimised_graph_dir() is None and not OnnxPruner(exported.onnx).optimised_from_cache
    (tmp_path / "file").write_text("a file where the cache folder would be")
    monkeypatch.setenv("VSMATCH_CACHE_DIR", str(tmp_path / "file"))
    assert not OnnxPruner(exported.onnx).optimised_from_cache
