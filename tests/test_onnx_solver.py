"""The pieces of the ONNX export that need no full export: the in-graph Jacobi eigen-solver,
the graph's output definitions against the torch backend's, and the parity checker itself."""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

from vsmatch.export import compare, export_ready, reductions_as_matmul, tidy, torch_outputs
from vsmatch.export.graph import DECISIONS, graph_outputs
from vsmatch.geometry import eight_point_design, smallest_eigenvector_jacobi, weighted_eight_point

FIXTURES = Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "official"


def _esign(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
    return float(min(np.abs(a - b).max(), np.abs(a + b).max()))


@pytest.fixture(scope="module")
def official():
    """The converted official random-weight network and the fixture inputs (fail if absent)."""
    ck = FIXTURES / "official_format_random.pth"
    if not ck.is_file():
        pytest.fail(f"official fixtures missing: {ck}", pytrace=False)
    from weights_tools.convert import load_official

    z = np.load(FIXTURES / "official_reference_outputs.npz", allow_pickle=False)
    return load_official(ck).eval(), z


def _case(z, name: str, n: int | None = None):
    x = np.ascontiguousarray(z[f"{name}_x"][:1, 0, :n])
    return x, np.ascontiguousarray(z[f"{name}_img1"][:1, 0]), np.ascontiguousarray(z[f"{name}_img2"][:1, 0])


def _eight_point_system(rng: np.random.Generator, n: int, noise: float, inliers: float) -> torch.Tensor:
    """X^T W X of a random two-view scene, float32 as in the network: (1, 9, 9)."""
    ang = rng.uniform(0, 0.3)
    R = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    t = rng.normal(size=3)
    X = np.c_[rng.uniform(-1, 1, (n, 2)), np.ones(n)] * rng.uniform(2, 8, (n, 1))
    X2 = X @ R.T + t
    x = np.c_[X[:, :2] / X[:, 2:], X2[:, :2] / X2[:, 2:]]
    k = int(n * (1 - inliers))
    x[:k] = rng.uniform(-1, 1, (k, 4))
    x += rng.normal(0, noise, x.shape)
    w = rng.random(n) ** 4
    w /= w.sum()
    A = eight_point_design(torch.from_numpy(x[None]).float())
    return A.transpose(1, 2) @ (torch.from_numpy(w[None, :, None]).float() * A)


@pytest.mark.parametrize("noise,inliers", [(1e-3, 0.3), (0.0, 1.0), (1e-2, 0.1), (1e-4, 0.9)])
def test_jacobi_matches_eigh(noise: float, inliers: float) -> None:
    """Against float64 eigh of the same (upper-triangle) matrix: float64 rounding only, also
    for an exact scene (smallest eigenvalue ~0) and for weak inlier sets."""
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(40):
        A = _eight_point_system(rng, int(rng.integers(16, 1500)), noise, inliers)
        ref = torch.linalg.eigh(A.double(), UPLO="U")[1][:, :, 0]
        got = smallest_eigenvector_jacobi(A.double())
        assert got.dtype == torch.float64
        worst = max(worst, _esign(got, ref))
    assert worst < 1e-10


def test_jacobi_reads_upper_triangle_and_batches() -> None:
    """A float32 X^T W X is not exactly symmetric; like eigh(UPLO='U') only the upper triangle
    counts.  Each batch element is solved on its own."""
    rng = np.random.default_rng(3)
    A = torch.cat([_eight_point_system(rng, 300, 1e-3, 0.3) for _ in range(4)])
    lower_noise = torch.tril(torch.randn(4, 9, 9, dtype=torch.float64), -1) * 1e-3
    Ad = A.double() + lower_noise  # only below the diagonal
    ref = torch.linalg.eigh(Ad, UPLO="U")[1][:, :, 0]
    got = smallest_eigenvector_jacobi(Ad)
    for b in range(4):
        assert _esign(got[b], ref[b]) < 1e-10
    # float32 in, float32 out, as the network's e_hat
    assert smallest_eigenvector_jacobi(A).dtype == torch.float32


def test_weighted_eight_point_solvers_agree() -> None:
    torch.manual_seed(0)
    x = torch.randn(3, 400, 4) * 0.5
    logits = torch.randn(3, 2, 400)
    a = weighted_eight_point(x, logits)
    b = weighted_eight_point(x, logits, solver="jacobi")
    for i in range(3):
        assert _esign(a[i], b[i]) < 1e-9  # both solve the float64 system
    assert torch.allclose(b.norm(dim=1), torch.ones(3), atol=1e-6)
    with pytest.raises(ValueError, match="unknown eigen solver"):
        weighted_eight_point(x, logits, solver="svd")


# slow: its own dynamo export of the unrolled sweeps (74 s on an AMD EPYC with vsmatch.export.tidy,
# 161 s with onnxscript's rewriter); the default run exports the whole network with this solver
# in test_onnx_export.py.
@pytest.mark.slow
def test_jacobi_exports_to_plain_onnx(tmp_path: Path) -> None:
    """The solver alone, exported with a dynamic N: standard operators only, and onnxruntime
    matches PyTorch's eigh path at several N."""
    import onnx
    import onnxruntime as ort

    class EightPoint(torch.nn.Module):
        def forward(self, x: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
            return weighted_eight_point(x, logits, solver="jacobi")

    torch.manual_seed(1)
    n = torch.export.Dim("N", min=16)
    path = tmp_path / "ep.onnx"
    prog = torch.onnx.export(EightPoint(), (torch.randn(1, 100, 4), torch.randn(1, 2, 100)), None,
                             dynamo=True, opset_version=18, input_names=["x", "logits"],
                             dynamic_shapes={"x": {1: n}, "logits": {2: n}}, optimize=False)
    tidy(prog.model)  # as vsmatch.export does
    prog.save(str(path))
    model = onnx.load(str(path))
    assert {nd.domain for nd in model.graph.node} <= {""}, "custom operator in the graph"
    assert "Eig" not in {nd.op_type for nd in model.graph.node}
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for N in (16, 517, 2000):
        x, lg = torch.randn(1, N, 4) * 0.5, torch.randn(1, 2, N)
        (got,) = sess.run(None, {"x": x.numpy(), "logits": lg.numpy()})
        assert _esign(got, weighted_eight_point(x, lg)) < 1e-5


def test_network_jacobi_path_equals_eigh_path(official) -> None:
    """The switch only changes the final solve: same decisions, E to float32 eigh accuracy."""
    net, z = official
    x, i0, i1 = _case(z, "caseC")
    ref = torch_outputs(net, x, i0, i1)
    jac = copy.deepcopy(net)
    jac.eigen_solver = "jacobi"
    got = torch_outputs(jac, x, i0, i1)
    for k in DECISIONS + ("kept",):
        np.testing.assert_array_equal(got[k], ref[k])
    assert _esign(got["E"], ref["E"]) < 1e-5
    # The export-ready copy (jacobi, unchunked attention, unfused q/k/v) is the same function
    # in another float32 summation order: with these random weights a few iteration-2 kNN
    # slots swap, so it is held to the export's own standard (decisions within float32
    # margins, outputs equal with its decisions replayed).
    ready = torch_outputs(export_ready(net), x, i0, i1)
    chk = compare(ready, net, x, i0, i1)
    assert chk.passed, chk.failures
    assert chk.replay_E_max_diff < 1e-3 and chk.replay_scores_max_diff < 1e-3
    assert net.eigen_solver == "eigh"  # export_ready copies; the caller's net is untouched


def test_graph_outputs_match_torch_backend(official) -> None:
    """The exported scores / kept definitions are the torch backend's (scores_from_output)."""
    from vsmatch.runtime.torch_backend import scores_from_output

    net, z = official
    x, i0, i1 = _case(z, "caseC")
    with torch.inference_mode():
        out = net(*(torch.from_numpy(a) for a in (x, i0, i1)))
        g = [t.numpy() for t in graph_outputs(out)]
    scores, kept = scores_from_output(out, x.shape[1])
    np.testing.assert_array_equal(g[0], scores)
    np.testing.assert_array_equal(g[3], kept)
    assert g[1].shape == (3, 3) and g[2].shape == (x.shape[1],)


def test_compare_accepts_pytorch_and_rejects_broken_outputs(official) -> None:
    """The checker the export and the parity tests rely on: PyTorch's own outputs pass with
    zero differences; each kind of corruption a broken graph could produce is caught."""
    net, z = official
    x, i0, i1 = _case(z, "caseC", 200)
    good = torch_outputs(net, x, i0, i1)
    net64 = copy.deepcopy(net).double()
    chk = compare(good, net, x, i0, i1, net64=net64)
    assert chk.passed, chk.failures
    assert chk.kept_identical and chk.all_decisions_identical
    assert chk.replay_E_max_diff == 0 and chk.scores_max_diff == 0

    def broken(**change):
        g = {k: v.copy() for k, v in good.items()}
        for k, fn in change.items():
            g[k] = fn(g[k])
        return compare(g, net, x, i0, i1, net64=net64)

    def swap_slots(a):  # one kNN row with its nearest and farthest neighbour swapped
        a[5, [1, -1]] = a[5, [-1, 1]]
        return a

    def drop_best(a):  # the best-scored point replaced by a pruned one
        a[0] = np.setdiff1d(np.arange(x.shape[1]), a)[0]
        return a

    cases = {
        "knn_it1": broken(knn_it1=swap_slots),
        "idx_prune1": broken(idx_prune1=drop_best),
        "kept order": broken(kept=lambda a: a[::-1].copy()),
        "E": broken(E=lambda e: e + 1e-2),
        "scores": broken(scores=lambda s: s * 0.99),
        "sizes": broken(kept=lambda a: a[:-1].copy()),
    }
    for what, c in cases.items():
        assert not c.passed, f"a graph with a wrong {what} passed the check"


def test_reductions_rewrite_is_equivalent(tmp_path: Path) -> None:
    """The MatMul rewrite of point-axis means/sums gives the same numbers (float32 rounding)
    for the InstanceNorm shapes, keepdims or not, and leaves other reductions alone."""
    import onnx
    import onnxruntime as ort

    class Norms(torch.nn.Module):
        def forward(self, a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, ...]:
            v, m = torch.var_mean(a, dim=(1, 2), keepdim=True, correction=0)
            return (v, m, b.mean(1), b.sum(1, keepdim=True), b.mean(-1), a.amax(2))

    n = torch.export.Dim("N", min=2)
    args = (torch.randn(1, 50, 9, 16), torch.randn(1, 50, 16))
    prog = torch.onnx.export(Norms(), args, None, dynamo=True, opset_version=18,
                             dynamic_shapes={"a": {1: n}, "b": {1: n}})
    model = prog.model_proto
    before = onnx.ModelProto()
    before.CopyFrom(model)
    count = reductions_as_matmul(model)
    assert count >= 4
    left = {nd.op_type for nd in model.graph.node}
    assert "ReduceMax" in left  # not a mean/sum: untouched
    run = lambda m, feed: ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, feed)
    for N in (7, 300):
        feed = {i.name: np.random.default_rng(N).normal(3, 2, (1, N, *s)).astype(np.float32)
                for i, s in zip(model.graph.input, ((9, 16), (16,)))}
        for a, b in zip(run(before, feed), run(model, feed)):
            assert a.shape == b.shape
            np.testing.assert_allclose(b, a, rtol=2e-5, atol=1e-5)
