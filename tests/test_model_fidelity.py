"""Output identity with the official VSFormer on its reference fixtures.

``../shared/fixtures/official`` (FIXTURES.md) holds official-format random checkpoints and the
official model's outputs on three cases.  The converted checkpoint, run in float64, must give
every kNN and pruning index exactly and the floats within the FIXTURES.md tolerances; float32
must pass with the reference decisions injected.  ``VSMATCH_OFFICIAL_FIXTURES`` points the same
tests at another folder of the same format (e.g. a holdout set).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from weights_tools.convert import convert_state_dict, load_official, read_official
from weights_tools.verify import find_cases, run_case

@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One intra-op thread: on this shared 2-core machine two OpenMP threads competing with
    other processes spin-wait and run up to 30x slower; results do not depend on it."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


FIXTURES = Path(
    os.environ.get("VSMATCH_OFFICIAL_FIXTURES", Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "official")
)
CHECKPOINTS = {
    "default": "official_format_random.pth",
    "light": "official_format_random_light.pth",
}
PREFIXED = "official_format_random_module_prefix.pth"
REFERENCE = "official_reference_outputs.npz"


def _need(name: str) -> Path:
    p = FIXTURES / name
    if not p.is_file():
        pytest.fail(f"official fixture missing: {p} (see ../shared/fixtures/official/FIXTURES.md)", pytrace=False)
    return p


@pytest.fixture(scope="module")
def reference():
    return np.load(_need(REFERENCE), allow_pickle=False)


@pytest.fixture(scope="module", params=["default", "light"])
def nets(request):
    variant = request.param
    path = _need(CHECKPOINTS[variant])
    net64 = load_official(path, variant).double()
    net32 = load_official(path, variant)
    return variant, net64, net32


def _assert_passed(results):
    for r in results:
        assert r.passed, r.line()


def test_every_case_float64_and_float32_injected(nets, reference):
    variant, net64, net32 = nets
    cases = find_cases(reference, variant)
    assert len(cases) >= 3, cases
    with torch.no_grad():
        for case in cases:
            _assert_passed(run_case(net64, net32, reference, case, variant, info=False))


def test_reference_path_matches_fixtures(nets, reference):
    """The plain eager path (no folding, materialised edges and attention) is exact too."""
    variant, net64, _ = nets
    case = find_cases(reference, variant)[-1]
    net64.set_fast(False)
    try:
        _assert_passed(run_case(net64, None, reference, case, variant))
    finally:
        net64.set_fast(True)


def test_module_prefix_checkpoint_is_identical(reference):
    plain, _ = convert_state_dict(read_official(_need(CHECKPOINTS["default"])))
    pref, _ = convert_state_dict(read_official(_need(PREFIXED)))
    assert plain.keys() == pref.keys()
    for k in plain:
        assert torch.equal(plain[k], pref[k]), k
    net64 = load_official(_need(PREFIXED), "default").double()
    case = find_cases(reference, "default")[-1]
    _assert_passed(run_case(net64, None, reference, case, "default"))


