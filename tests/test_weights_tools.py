"""``python -m weights_tools``: convert / inspect / verify, and every bad-checkpoint case."""
from __future__ import annotations

import os
import subprocess
import sys
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

from vsmatch.errors import WeightsError
from vsmatch.model import load
from weights_tools.convert import convert_file, convert_state_dict, key_map, read_official

REPO = Path(__file__).resolve().parents[1]
FIXTURES = Path(
    os.environ.get("VSMATCH_OFFICIAL_FIXTURES", REPO.parent / "shared" / "fixtures" / "official")
)
STATE_DICT_TXT = REPO.parent / "shared" / "reference"


def _need(name: str) -> Path:
    p = FIXTURES / name
    if not p.is_file():
        pytest.fail(f"official fixture missing: {p}", pytrace=False)
    return p


def run_tool(*args, timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, "-m", "weights_tools", *map(str, args)],
        cwd=str(REPO), env=env, capture_output=True, text=True, timeout=timeout,
    )


@pytest.fixture(scope="module")
def official_sd() -> dict:
    return read_official(_need("official_format_random.pth"))


@pytest.fixture(scope="module")
def small_reference(tmp_path_factory) -> Path:
    """The fixtures' smallest case alone (keeps the CLI runs short)."""
    z = np.load(_need("official_reference_outputs.npz"), allow_pickle=False)
    keep = {k: z[k] for k in z.files if k.startswith(("caseC_", "light_caseC_"))}
    path = tmp_path_factory.mktemp("ref") / "caseC.npz"
    np.savez(path, **keep)
    return path


@pytest.mark.parametrize("variant,txt", [("default", "vsformer_state_dict.txt"), ("light", "vsformer_light_state_dict.txt")])
def test_key_map_covers_the_documented_state_dict(variant, txt):
    path = STATE_DICT_TXT / txt
    if not path.is_file():
        pytest.fail(f"reference state_dict listing missing: {path}", pytrace=False)
    keys = [ln.split()[0] for ln in path.read_text().splitlines() if ln and not ln.startswith("#")]
    mapping, dropped = key_map(variant)
    assert set(mapping) | dropped == set(keys)
    assert not set(mapping) & dropped
    assert len(set(k for k, _ in mapping.values())) == len(mapping)  # one-to-one


def test_convert_inspect_and_load(tmp_path):
    out = tmp_path / "w.safetensors"
    r = run_tool("convert", _need("official_format_random_module_prefix.pth"), out, "--variant", "default")
    assert r.returncode == 0, r.stderr
    r = run_tool("inspect", out)
    assert r.returncode == 0, r.stderr
    assert "variant:    default" in r.stdout and "parameters: 2,271,775" in r.stdout
    assert "source_sha256: f530fe3a2ad696a8" in r.stdout
    r = run_tool("inspect", _need("official_format_random.pth"))
    assert r.returncode == 0, r.stderr
    assert "2,271,775 used (2,568,991 in the official state_dict" in r.stdout
    net = load(out)
    assert net.variant == "default" and not net.training


def test_bare_and_wrapped_state_dicts_convert_identically(tmp_path, official_sd):
    bare = tmp_path / "bare.pth"
    torch.save(OrderedDict(official_sd), bare)
    a, _ = convert_state_dict(read_official(bare))
    b, _ = convert_state_dict(official_sd)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_light_variant_autodetected_and_checked(tmp_path):
    out = tmp_path / "l.safetensors"
    meta = convert_file(_need("official_format_random_light.pth"), out)
    assert meta["variant"] == "light"
    r = run_tool("convert", _need("official_format_random_light.pth"), out, "--variant", "default")
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0
    assert "is an official 'light' VSFormer checkpoint, not 'default'" in r.stderr


def _bad_files(tmp: Path, sd: dict) -> dict[str, tuple[Path, str]]:
    good = _need("official_format_random.pth")
    trunc = tmp / "truncated.pth"
    trunc.write_bytes(good.read_bytes()[: 200_000])
    foreign = tmp / "foreign.pth"
    torch.save({"state_dict": {"x": np.float64}}, foreign)  # a pickled global, refused
    notdict = tmp / "notdict.pth"
    torch.save([torch.zeros(1)], notdict)
    nontensor = tmp / "nontensor.pth"
    torch.save({"state_dict": {"mlp0.0.weight": 3}}, nontensor)
    missing = tmp / "missing.pth"
    torch.save({k: v for k, v in sd.items() if k != "iter1.inlier_predictor.1.bias"}, missing)
    unknown = tmp / "unknown.pth"
    torch.save({**sd, "iter1.extra.weight": torch.zeros(1)}, unknown)
    shape = tmp / "shape.pth"
    torch.save({**sd, "mlp0.0.weight": torch.zeros(128, 5, 1, 1)}, shape)
    garbage = tmp / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint at all")
    other = tmp / "other.pth"
    torch.save({"fc.weight": torch.zeros(2, 2)}, other)
    return {
        "truncated": (trunc, "truncated or corrupt"),
        "foreign": (foreign, "not a plain tensor checkpoint"),
        "notdict": (notdict, "holds no state_dict"),
        "nontensor": (nontensor, "not a plain tensor dict"),
        "missing": (missing, "missing key 'iter1.inlier_predictor.1.bias'"),
        "unknown": (unknown, "unknown key 'iter1.extra.weight'"),
        "shape": (shape, "mlp0.0.weight has shape (128, 5, 1, 1)"),
        "garbage": (garbage, "not a PyTorch checkpoint"),
        "other": (other, "not an official VSFormer state_dict"),
    }


def test_bad_checkpoints_raise_clear_errors(tmp_path, official_sd):
    for name, (path, msg) in _bad_files(tmp_path, official_sd).items():
        with pytest.raises(WeightsError, match=msg.replace("(", r"\(").replace(")", r"\)")) as exc:
            convert_file(path, tmp_path / "out.safetensors")
        assert "\n" not in str(exc.value), name
    r = run_tool("convert", tmp_path / "truncated.pth", tmp_path / "o.safetensors")
    assert r.returncode == 2 and r.stderr.startswith("error: ") and r.stderr.count("\n") == 1
    r = run_tool("inspect", tmp_path / "missing.pth")
    assert r.returncode == 2 and "missing key" in r.stderr


def test_verify_cli_passes_and_detects_a_change(tmp_path, small_reference, official_sd):
    r = run_tool("verify", _need("official_format_random.pth"), small_reference)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "caseC    f64     PASS" in r.stdout and "caseC    f32inj  PASS" in r.stdout
    r = run_tool("verify", _need("official_format_random_light.pth"), small_reference, "--variant", "light")
    assert r.returncode == 0, r.stdout + r.stderr
    # one LayerNorm weight slightly off: verify must fail (exit 1)
    sd = dict(official_sd)
    sd["iter1.transformer.output.norm.weight"] = sd["iter1.transformer.output.norm.weight"] * 1.001
    bad = tmp_path / "perturbed.pth"
    torch.save({"state_dict": sd}, bad)
    r = run_tool("verify", bad, small_reference)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "FAIL" in r.stdout


def test_half_rounds_each_parameter_to_float16_and_keeps_the_buffers(tmp_path):
    """``half``: parameters stored as float16, BatchNorm buffers and the first stage
    (``--keep-float32``, default ``embed.,encoder1.``) kept float32, the loaded network exactly
    the original with each other parameter rounded to float16; ``--keep-float32 ''`` halves
    every parameter (about half the bytes); a file that is not a vsmatch safetensors is refused
    with a one-line error and exit 2. (How much the rounding moves the evaluation is a property
    of the weights: see docs/training.md.)"""
    from safetensors import safe_open

    from vsmatch.model import VSFormer, VSFormerConfig
    from vsmatch.training.train import save_weights

    # A float32 file of its own (the shipped weights may already be stored as float16), with
    # side inputs as the shipped configuration has them.
    torch.manual_seed(0)
    src = save_weights(VSFormer(VSFormerConfig(side_inputs=("ratio", "mutual"))), tmp_path / "float32.safetensors")
    full = load(src)
    buffers = ("running_mean", "running_var", "num_batches_tracked")
    outs = {}
    for keep, first_stage in ((None, ("embed.", "encoder1.")), ("", ())):
        out = outs[keep] = tmp_path / f"half-{'default' if keep is None else 'all'}.safetensors"
        r = run_tool("half", src, out, *(() if keep is None else ("--keep-float32", keep)))
        assert r.returncode == 0, r.stderr
        with safe_open(str(out), framework="pt") as fh:
            dtypes = {k: fh.get_tensor(k).dtype for k in fh.keys()}
            meta = fh.metadata()
        assert all(d == torch.float32 for k, d in dtypes.items() if k.endswith(buffers[:2]))
        # float16 exactly where not kept (k.startswith(()) is False: '' halves everything)
        assert all((d == torch.float32) == k.startswith(first_stage) for k, d in dtypes.items()
                   if not k.endswith(buffers))
        assert meta["stored_dtype"].startswith("float16") and len(meta["halved_from_sha256"]) == 64
        half = load(out)
        assert next(half.parameters()).dtype == torch.float32
        # Exactly the float16 rounding of every other parameter, the rest untouched.
        for (k, a), b in zip(full.state_dict().items(), half.state_dict().values()):
            want = a.half().float() if not k.endswith(buffers) and not k.startswith(first_stage) else a
            assert torch.equal(b, want), k
        assert any(not torch.equal(a, b) for a, b in zip(full.state_dict().values(), half.state_dict().values()))
    size = {keep: out.stat().st_size for keep, out in outs.items()}
    assert 0.45 < size[""] / src.stat().st_size < 0.55 and size[""] < size[None]
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    r = run_tool("half", bad, tmp_path / "x.safetensors")
    assert r.returncode == 2 and r.stderr.startswith("error: ") and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.safetensors").exists()
