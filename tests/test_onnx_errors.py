"""Bad input to the ONNX backend and to ``export-onnx``: one clear line, never a traceback.

No real export here: the foreign graphs are tiny hand-made ONNX models.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from conftest import read_gt_pair, run_cli, run_cli_cases
from vsmatch.errors import InputError, TooFewMatchesError, VsmatchError, WeightsError
from vsmatch.runtime import get_pruner
from vsmatch.runtime import DEFAULT_WEIGHTS_FILE
from vsmatch.runtime.onnx_backend import WEIGHTLESS_GRAPH, OnnxPruner, _input_difference, fill_weightless


def _graph(path: Path, x_shape=(1, "N", 4), names=("x", "image0", "image1"),
           outputs=("scores", "E", "epi", "kept"), meta: dict | None = None) -> Path:
    """A runnable graph with the given signature (outputs are cheap functions of x)."""
    ins = [helper.make_tensor_value_info(names[0], TensorProto.FLOAT, list(x_shape))]
    ins += [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 3, 120, 160]) for n in names[1:]]
    nodes, outs = [], []
    for o in outputs:
        nodes.append(helper.make_node("Identity", [names[0]], [o]))
        outs.append(helper.make_tensor_value_info(o, TensorProto.FLOAT, None))
    model = helper.make_model(helper.make_graph(nodes, "g", ins, outs),
                              opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    if meta:
        helper.set_model_props(model, meta)
    onnx.save_model(model, str(path))
    return path


def _one_line(exc: BaseException) -> str:
    msg = str(exc)
    assert "\n" not in msg and "Traceback" not in msg, msg
    return msg


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="ONNX file not found") as e:
        OnnxPruner(tmp_path / "nope.onnx")
    _one_line(e.value)


@pytest.mark.parametrize("content", [b"", b"this is not a protobuf \x00\xff" * 50])
def test_corrupt_file(tmp_path: Path, content: bytes) -> None:
    p = tmp_path / "bad.onnx"
    p.write_bytes(content)
    with pytest.raises(WeightsError, match="cannot load ONNX graph") as e:
        OnnxPruner(p)
    _one_line(e.value)


def test_truncated_graph(tmp_path: Path) -> None:
    good = _graph(tmp_path / "g.onnx")
    p = tmp_path / "cut.onnx"
    p.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(WeightsError) as e:
        OnnxPruner(p)
    _one_line(e.value)


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"x_shape": (1, "N", 3)}, "input 'x' is tensor\\(float\\) \\[1, 'N', 3\\], expected float32 \\(1, N, 4\\)"),
        ({"x_shape": (1, 2000, 4)}, "input 'x'"),  # N frozen at export time
        ({"names": ("points", "image0", "image1")}, "no input 'x'; 1 other input: 'points'"),
        ({"outputs": ("scores", "E", "epi")}, "no output 'kept'"),
        ({"meta": {"vsmatch_format": "something.else"}}, "not a vsmatch pruner"),
    ],
)
def test_graph_that_does_not_fit(tmp_path: Path, kw: dict, match: str) -> None:
    p = _graph(tmp_path / "foreign.onnx", **kw)
    with pytest.raises(WeightsError, match=match) as e:
        OnnxPruner(p)
    _one_line(e.value)


def test_call_input_checks(tmp_path: Path) -> None:
    """A graph with the right signature accepts only well-formed pairs."""
    pr = OnnxPruner(_graph(tmp_path / "sig.onnx"))
    img = np.zeros((3, 120, 160), np.float32)
    with pytest.raises(TooFewMatchesError, match="at least 16"):
        pr(np.zeros((15, 4), np.float32), img, img)
    with pytest.raises(InputError, match="\\(N, 4\\)"):
        pr(np.zeros((100, 3), np.float32), img, img)
    with pytest.raises(InputError, match="model image 2"):
        pr(np.zeros((100, 4), np.float32), img, np.zeros((3, 60, 80), np.float32))
    bad = np.zeros((100, 4), np.float32)
    bad[3, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        pr(bad, img, img)


@pytest.mark.parametrize("backend", ["torch", "onnx"])
def test_both_backends_refuse_bad_input_alike(tmp_path: Path, backend: str) -> None:
    """The same bad input raises the same error type, with the same message, in both backends."""
    from vsmatch.runtime.torch_backend import TorchPruner

    pr = TorchPruner() if backend == "torch" else OnnxPruner(_graph(tmp_path / "sig.onnx"))
    img = np.zeros((3, 120, 160), np.float32)
    nan = np.zeros((100, 4), np.float32)
    nan[3, 1] = np.nan
    cases = [(np.zeros((15, 4), np.float32), img, TooFewMatchesError, "at least 16"),
             (np.zeros((100, 3), np.float32), img, InputError, "\\(N, 4\\)"),
             (np.zeros((100, 4), np.float32), np.zeros((3, 60, 80), np.float32), InputError, "model image 2"),
             (nan, img, InputError, "NaN")]
    for xn, img1, error, match in cases:
        with pytest.raises(error, match=match) as e:
            pr(xn, img, img1)
        assert type(e.value) is error
        _one_line(e.value)


def test_get_pruner_onnx_graphs(tmp_path: Path, monkeypatch) -> None:
    """backend "onnx" without a graph runs the shipped weightless graph with the weights; a
    weightless graph alone, or a graph with weights of its own plus a weights file, is refused."""
    monkeypatch.setenv("VSMATCH_CACHE_DIR", str(tmp_path / "cache"))
    pr = get_pruner(backend="onnx")
    assert pr.backend == "onnx" and pr.weights == DEFAULT_WEIGHTS_FILE
    with pytest.raises(WeightsError, match="not found"):
        get_pruner(backend="onnx", onnx="/nonexistent/vsformer.onnx")
    before = sorted((tmp_path / "cache").rglob("*.onnx"))
    with pytest.raises(WeightsError, match="is weightless .* --weights FILE.safetensors") as e:
        get_pruner(backend="onnx", onnx=str(WEIGHTLESS_GRAPH))
    _one_line(e.value)
    assert sorted((tmp_path / "cache").rglob("*.onnx")) == before  # nothing cached for it
    own = _graph(tmp_path / "own.onnx")
    with pytest.raises(WeightsError, match="holds its own weights") as e:
        get_pruner(backend="onnx", onnx=str(own), weights=str(DEFAULT_WEIGHTS_FILE))
    _one_line(e.value)
    with pytest.raises(WeightsError, match="holds its own weights"):
        fill_weightless(own, DEFAULT_WEIGHTS_FILE)


def test_input_difference_stays_short() -> None:
    """A graph of hundreds of inputs (the weightless one, say) gets a short message."""
    got = {"x", "image0", "image1"} | {f"layer{i}.weight" for i in range(500)}
    msg = _input_difference(got, {"x", "image0", "image1"})
    assert msg.startswith("500 other inputs: 'layer0.weight', 'layer1.weight', 'layer10.weight', ...")
    assert len(msg) < 200


# ----------------------------------------------------------------------------- CLI


def _assert_cli_error(r, code: int, *needles: str) -> None:
    err = r.stderr.strip()
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for s in needles:
        assert s in lines[0], lines[0]


@pytest.fixture(scope="module")
def pair_args(shared_data: Path, tmp_path_factory) -> list[str]:
    p = read_gt_pair(shared_data / "strecha", 0)
    d = tmp_path_factory.mktemp("k")
    np.savetxt(d / "K0.txt", p["K0"])
    np.savetxt(d / "K1.txt", p["K1"])
    return [str(p["image0"]), str(p["image1"]), "--K", str(d / "K0.txt"), "--K2", str(d / "K1.txt"),
            "--method", "vsformer+magsac", "--backend", "onnx"]


def test_cli_pair_bad_graphs(tmp_path: Path, pair_args: list[str]) -> None:
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\x08\x07garbage" * 100)
    foreign = _graph(tmp_path / "foreign.onnx", x_shape=(1, "N", 3))
    _assert_cli_error(run_cli("pair", *pair_args, "--onnx", tmp_path / "missing.onnx"), 2, "ONNX file not found")
    _assert_cli_error(run_cli("pair", *pair_args, "--onnx", corrupt), 2, "cannot load ONNX graph")
    _assert_cli_error(run_cli("pair", *pair_args, "--onnx", foreign), 2, "input 'x'", "export-onnx")
    _assert_cli_error(run_cli("pair", *pair_args, "--onnx", WEIGHTLESS_GRAPH), 2, "is weightless", "--weights")
    _assert_cli_error(run_cli("pair", *pair_args, "--onnx", foreign, "--weights", tmp_path / "none.safetensors"),
                      2, "weights file not found")


def test_cli_export_bad_arguments(tmp_path: Path) -> None:
    """Each bad argument: exit 2, one line, before torch is imported (it used to take the
    3-4 s of the import) -- but for unreadable weights, which takes reading them."""
    out = str(tmp_path / "g.onnx")
    cases = [
        (["--weights", str(tmp_path / "nope.safetensors"), "--out", out], "weights file not found"),
        (["--out", str(tmp_path / "no" / "such" / "g.onnx")], "output folder does not exist"),
        (["--out", str(tmp_path / "g.pt")], "must end in .onnx"),
        (["--out", out, "--opset", "11"], "--opset 11"),
        (["--out", out, "--check-sizes", "abc"], "--check-sizes"),
        (["--out", out, "--check-sizes", "8"], ">= 16"),
        (["--out", out, "--tolerance", "0"], "--tolerance"),
    ]
    proc = run_cli_cases([["export-onnx", *args] for args, _ in cases])
    assert proc.stdout.splitlines() == ["2 False False"] * len(cases), proc.stdout + proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(errors) == len(cases), proc.stderr
    for (_, needle), line in zip(cases, errors):
        assert line.startswith("error: ") and needle in line, line
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 64)
    _assert_cli_error(run_cli("export-onnx", "--weights", junk, "--out", out), 2, "cannot read weights")
    assert not any(tmp_path.glob("*.onnx*")), "a failed export left a file behind"


def test_export_rejects_bad_requests_before_loading(tmp_path: Path) -> None:
    from vsmatch.export import export_onnx

    with pytest.raises(InputError, match="opset"):
        export_onnx("default", tmp_path / "g.onnx", opset=30)
    with pytest.raises(VsmatchError):
        export_onnx(tmp_path / "missing.safetensors", tmp_path / "g.onnx")


def test_cli_pair_backend_onnx_without_a_graph(pair_args: list[str], tmp_path: Path) -> None:
    """--backend onnx alone runs the shipped weightless graph with the default weights: the
    pose of --backend auto, which runs the same graph."""
    poses = []
    for backend in ("onnx", "auto"):
        args = [a if a != "onnx" else backend for a in pair_args]
        r = run_cli("pair", *args, "--json", tmp_path / f"{backend}.json")
        assert r.returncode == 0, r.stderr
        poses.append(np.array(json.loads((tmp_path / f"{backend}.json").read_text())["R"]))
    np.testing.assert_allclose(poses[0], poses[1], atol=1e-9)
