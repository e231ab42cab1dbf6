"""The harsh-relighting instance of the synthetic benchmark (splatkit synth --lighting harsh)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from splatkit.cli import build_parser
from splatkit.datasets.images import load_image
from splatkit.synth.generate import SUITES, _scene_and_rng, generate_suite
from splatkit.synth.lighting import (
    HARSH_MIN_AMBIENT_RATIO,
    HARSH_MIN_ANGLE_DEG,
    HARSH_MIN_TEMPERATURE,
    Lighting,
    harsh_lighting,
    lighting_difference,
    random_lighting,
)


@pytest.fixture(scope="module")
def suites(tmp_path_factory):
    """The tiny suite written with mild and with harsh lighting."""
    root = tmp_path_factory.mktemp("synth_lighting")
    generate_suite("tiny", root / "mild", progress=False)
    generate_suite("tiny", root / "harsh", progress=False, lighting="harsh")
    return root / "mild" / "Tiny", root / "harsh" / "Tiny"


@pytest.mark.parametrize("name", ["Cantina", "Lounge", "Pots", "Garden"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_harsh_lighting_changes_direction_colour_and_ambient(name, seed):
    scene, rng = _scene_and_rng(name, SUITES["paslcd-like"], seed)
    base = random_lighting(rng, scene)
    harsh = harsh_lighting(np.random.default_rng(seed), scene, base)
    angle, temperature, ambient = lighting_difference(base, harsh, scene.target)
    assert angle >= HARSH_MIN_ANGLE_DEG and temperature >= HARSH_MIN_TEMPERATURE
    assert ambient >= HARSH_MIN_AMBIENT_RATIO
    assert harsh.ambient.max() < 0.9  # brighter ambient stays below clipping


def test_lighting_difference_of_identical_lightings_is_none():
    scene, rng = _scene_and_rng("Pots", SUITES["paslcd-like"], 0)
    light = random_lighting(rng, scene)
    angle, temperature, ambient = lighting_difference(light, light, scene.target)
    assert angle == pytest.approx(0, abs=1e-3) and temperature == 0 and ambient == 1


def test_harsh_instance_is_instance_1_relit(suites):
    mild, harsh = suites
    assert sorted(p.name for p in harsh.iterdir()) == ["Instance_1", "Instance_3"]
    one, three = harsh / "Instance_1", harsh / "Instance_3"
    # Same cameras, same 3D points, same inference capture and ground truth: only the reference's lighting differs.
    assert (one / "sparse/0/images.txt").read_text() == (three / "sparse/0/images.txt").read_text()
    xyz = [np.loadtxt(d / "sparse/0/points3D.txt", usecols=(1, 2, 3)) for d in (one, three)]
    np.testing.assert_array_equal(*xyz)
    for sub in ("gt_mask", "images"):
        for f in sorted((one / sub).glob("test_*")):
            assert f.read_bytes() == (three / sub / f.name).read_bytes(), f
    ref = sorted((one / "images").glob("ref_*"))
    diff = np.mean([np.abs(load_image(f) - load_image(three / "images" / f.name)).mean() for f in ref])
    assert diff > 0.05
    meta = json.loads((three / "scene.json").read_text())
    assert meta["lighting_change"] == "harsh" and not meta["same_lighting"]
    assert meta["lighting_difference"]["dominant_angle_deg"] >= HARSH_MIN_ANGLE_DEG
    assert Lighting.from_json(meta["lighting"]["reference"]).to_json() == meta["lighting"]["reference"]
    assert json.loads((one / "scene.json").read_text())["lighting_change"] == "none"


def test_harsh_option_leaves_the_other_instances_unchanged(suites):
    mild, harsh = suites
    for f in sorted((mild / "Instance_1").rglob("*")):
        if f.is_file():
            assert f.read_bytes() == (harsh / "Instance_1" / f.relative_to(mild / "Instance_1")).read_bytes(), f


def test_unknown_lighting_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="lighting"):
        generate_suite("tiny", tmp_path, progress=False, lighting="dramatic")


def test_cli_lighting_option():
    args = build_parser().parse_args(["synth", "--out", "x", "--lighting", "harsh"])
    assert args.lighting == "harsh"
    assert build_parser().parse_args(["synth", "--out", "x"]).lighting == "mild"


def test_lighting_losses_compare_each_instance_with_instance_1():
    import pandas as pd

    from splatkit.bench.lighting import lighting_losses

    rows = [("A", "Instance_1", 0.5), ("A", "Instance_2", 0.4), ("A", "Instance_3", 0.25),
            ("B", "Instance_1", 0.3), ("B", "Instance_2", 0.3)]  # B has no harsh instance
    long = pd.DataFrame([{"scene": s, "instance": i, "method": "m", "miou": v, "mf1": v} for s, i, v in rows])
    table = lighting_losses(long).set_index("lighting")
    assert list(table.index) == ["none", "mild", "harsh"]
    assert table.loc["mild", "d_miou_pct"] == pytest.approx(100 * (0.4 - 0.35) / 0.4)
    assert table.loc["harsh", "d_miou_pct"] == pytest.approx(50.0)  # scene A only: like with like
    assert table.loc["harsh", "scenes"] == 1 and table.loc["none", "d_miou_pct"] == 0
