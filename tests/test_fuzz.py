"""Damaged copies of a small clip: no crash, no hang, no traceback; exit 0 or 1 only.

The variants (bytes flipped, cut short, header bytes damaged, a block zeroed;
in MP4, Matroska and MPEG-TS) come from ``scripts/fuzz.py`` with a fixed seed,
so a failure here is reproduced by ``python scripts/fuzz.py --count 24 --seed 6``.
They run two at a time in subprocesses, each under a timeout; every variant is
then its own test case so a finding names the variant.
"""

from __future__ import annotations

import importlib.util
import sys

import pytest

from .conftest import REPO

COUNT, SEED = 24, 6


def _load_fuzz():
    spec = importlib.util.spec_from_file_location("stabcli_fuzz", REPO / "scripts" / "fuzz.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


fuzz = _load_fuzz()
VARIANTS = fuzz.variants(COUNT, SEED)


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz")
    return {o.variant.name: o for o in fuzz.run_all(COUNT, SEED, workers=2, folder=str(folder))}


def test_variants_cover_every_container_and_kind():
    assert {v.container for v in VARIANTS} == set(fuzz.CONTAINERS)
    assert {v.kind for v in VARIANTS} == set(fuzz.KINDS)


@pytest.mark.parametrize("variant", VARIANTS, ids=[v.name for v in VARIANTS])
def test_damaged_input_gets_a_clear_answer(outcomes, variant):
    o = outcomes[variant.name]
    assert o.passed, f"{o.verdict}: {o.detail}"


def test_the_judge_can_fail(tmp_path):
    # Negative control: a run that does not exit 0 or 1 must be a finding, or
    # the tests above would pass whatever stabcli did.
    v = fuzz.Variant("x.mp4", "mp4", "flip", 0)
    assert not fuzz.judge(v, 3, "Traceback (most recent call last):\n  boom", str(tmp_path), "x").passed
    assert not fuzz.judge(v, 3, "", str(tmp_path), "x").passed
    assert not fuzz.judge(v, 1, "stabilize: error: internal error (please report it): KeyError: 1",
                          str(tmp_path), "x").passed
    assert fuzz.judge(v, 1, "stabilize: error: x.mp4: no decodable video frame", str(tmp_path), "x").passed
