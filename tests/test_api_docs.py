"""docs/api.md's example runs as written (from the repository root), gives the example pair's
pose, and the OpenCV-shaped API on plain points says in one line what a method needs."""
from __future__ import annotations

import os
import re

import numpy as np
import pytest

import vsmatch
from conftest import REPO_ROOT
from vsmatch.errors import InputError
from vsmatch.geometry import rotation_error_deg, translation_error_deg

API_DOC = REPO_ROOT / "docs" / "api.md"


def api_example() -> str:
    blocks = re.findall(r"```python\n(.*?)```", API_DOC.read_text(), re.S)
    assert blocks, "no python block in docs/api.md"
    return blocks[0]


@pytest.fixture(scope="module")
def example_ns() -> dict:
    """The namespace after running docs/api.md's example in the repository root."""
    ns: dict = {}
    cwd = os.getcwd()
    os.chdir(REPO_ROOT)
    try:
        exec(compile(api_example(), str(API_DOC), "exec"), ns)  # noqa: S102 - our own docs
    finally:
        os.chdir(cwd)
    return ns


def test_api_doc_example_runs_and_finds_the_pose(example_ns: dict) -> None:
    T = np.loadtxt(REPO_ROOT / "examples" / "pair" / "pose_gt.txt")
    ns = example_ns
    # R, t are those of the network's E (the last recoverPose): the example pair's pose
    assert ns["R"].shape == (3, 3) and ns["t"].shape == (3, 1) and ns["mask"].dtype == np.uint8
    assert rotation_error_deg(ns["R"], T[:3, :3]) < 2.0
    assert translation_error_deg(ns["t"].ravel(), T[:3, 3]) < 5.0
    assert ns["mutual"].dtype == bool and 0 < ns["mutual"].mean() < 1
    assert rotation_error_deg(ns["result"].R, T[:3, :3]) < 2.0


def test_points_alone_say_what_each_method_needs(example_ns: dict) -> None:
    p1, p2, K = example_ns["points1"], example_ns["points2"], example_ns["K"]
    ratios, mutual = example_ns["ratios"], example_ns["mutual"]
    img1, img2 = example_ns["img1"], example_ns["img2"]
    cases = [
        (dict(), ["method vsformer+poselib needs image1= and image2=", "vsmatch.POSELIB"]),
        (dict(method=vsmatch.RATIO_POSELIB), ["needs ratios=", "knnMatch"]),
        (dict(image1=img1, image2=img2), ["these weights read each match's ratio and mutual",
                                          "ratios=", "mutual="]),
        (dict(image1=img1, image2=img2, ratios=ratios), ["read each match's mutual", "mutual="]),
        (dict(method=vsmatch.RATIO_POSELIB, ratios=ratios[:-1]), ["ratios has"]),
    ]
    for kwargs, needles in cases:
        with pytest.raises(InputError) as info:
            vsmatch.findEssentialMat(p1, p2, K, **kwargs)
        msg = str(info.value)
        assert "\n" not in msg and all(n in msg for n in needles), (kwargs, msg)
    # the classic methods need nothing more, and ratio+X works once given the ratios
    E, mask = vsmatch.findEssentialMat(p1, p2, K, method=vsmatch.POSELIB)
    assert E.shape == (3, 3) and mask.shape == (len(p1), 1) and mask.sum() > 50
    E, mask = vsmatch.findEssentialMat(p1, p2, K, method=vsmatch.RATIO_POSELIB, ratios=ratios)
    assert mask.sum() > 50 and not mask[ratios >= 0.8].any()  # only ratio-test survivors
