"""schemas/examples/{valid,invalid}: each valid example passes, each invalid one fails."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rigdata.io.jsonio import schema_dir, schema_errors

EXAMPLES = Path(__file__).resolve().parents[2] / "schemas" / "examples"
SCHEMAS = ["capture", "calibration", "stage-record", "shard-index", "pipeline"]


def _schema_of(path: Path) -> str:
    return next(s for s in sorted(SCHEMAS, key=len, reverse=True) if path.name.startswith(s + "-"))


@pytest.mark.parametrize("path", sorted((EXAMPLES / "valid").glob("*.json")), ids=lambda p: p.name)
def test_valid_examples(path):
    assert schema_errors(json.loads(path.read_text()), _schema_of(path)) == []


@pytest.mark.parametrize(
    "path", sorted((EXAMPLES / "invalid").glob("*.json")), ids=lambda p: p.name
)
def test_invalid_examples(path):
    assert schema_errors(json.loads(path.read_text()), _schema_of(path)), (
        f"{path.name} should be rejected"
    )


def test_every_schema_has_examples_and_a_version():
    for s in SCHEMAS:
        doc = json.loads((schema_dir() / f"{s}.schema.json").read_text())
        assert doc["$schema"].endswith("2020-12/schema")
        assert doc["properties"]["schema_version"] == {"const": "1.0"}
        assert list((EXAMPLES / "valid").glob(f"{s}-*.json")), s
        assert list((EXAMPLES / "invalid").glob(f"{s}-*.json")), s


def test_errors_name_the_place():
    doc = json.loads((EXAMPLES / "invalid" / "capture-bad-camera-role.json").read_text())
    errs = schema_errors(doc, "capture")
    assert any(e.startswith("views/0/camera:") for e in errs)


def test_pipeline_schema_is_generated_from_the_configs():
    from rigdata.config import pipeline_schema

    assert json.loads((schema_dir() / "pipeline.schema.json").read_text()) == pipeline_schema()


def test_pipeline_files_are_checked_against_the_schema(tmp_path):
    from rigdata.config import build
    from rigdata.errors import InputError

    for p in sorted((EXAMPLES.parents[1] / "pipelines").glob("*.toml")):
        build(p)  # every shipped pipeline is valid
    bad = tmp_path / "bad.toml"
    bad.write_text("[mvs]\nnum_planes = 'many'\n")
    with pytest.raises(InputError, match="pipeline.schema.json"):
        build(bad)


def test_code_defaults_are_rigdata_toml_and_du2net_toml_is_the_paper():
    """`pipelines/rigdata.toml` is the code defaults (issue 9); `du2net.toml` states the paper's
    method over them: SAD, argmin plane, every view a partner, no edge band, B.2's occluder test."""
    from rigdata.config import build

    root = EXAMPLES.parents[1] / "pipelines"
    defaults, quality, paper = (
        build(None),
        build(root / "rigdata.toml"),
        build(root / "du2net.toml"),
    )
    assert defaults == quality
    assert defaults["mvs"].cost.value == "zncc" and paper["mvs"].cost.value == "sad"
    assert not paper["mvs"].subplane and paper["mvs"].best_views_fraction == 1
    assert paper["confidence"].min_baseline_m == 0 and paper["confidence"].edge_band_px == 0
    assert paper["confidence"].min_distinctiveness == 0
    assert paper["mvs"].sgm_paths == 0 and paper["confidence"].min_partners == 2
    assert defaults["mvs"].sgm_paths == 0 and defaults["confidence"].min_partners == 2
    assert paper["occlusion"].occluder_margin_px == 0 and paper["occlusion"].delta_px == 1


def _departures(name: str) -> tuple[set, dict]:
    """The (stage, key) pairs in which `pipelines/<name>` departs from `rigdata.toml`, and its
    built configs."""
    import dataclasses

    from rigdata.config import build

    root = EXAMPLES.parents[1] / "pipelines"
    quality, other = build(root / "rigdata.toml"), build(root / name)
    diff = {
        (stage, f.name)
        for stage in quality
        if dataclasses.is_dataclass(quality[stage])
        for f in dataclasses.fields(quality[stage])
        if getattr(quality[stage], f.name) != getattr(other[stage], f.name)
    }
    return diff, other


def test_sgm_pipeline_is_rigdata_toml_with_the_aggregation_and_three_partners_only():
    """`pipelines/rigdata-sgm.toml` (issue 27, stop 50) departs from `rigdata.toml` in the
    semi-global aggregation's keys and the partners that must agree only."""
    diff, sgm = _departures("rigdata-sgm.toml")
    assert diff == {
        ("mvs", "sgm_paths"),
        ("confidence", "min_partners"),
        ("confidence", "min_partners_timing"),
    }
    assert sgm["mvs"].sgm_paths == 8 and (sgm["mvs"].sgm_p1, sgm["mvs"].sgm_p2) == (16, 128)
    assert sgm["mvs"].sgm_color and sgm["confidence"].min_partners == 3
    assert sgm["confidence"].min_partners_timing == 4


def test_dense_pipeline_is_rigdata_toml_with_the_wider_filter_and_the_gate_only():
    """`pipelines/rigdata-dense.toml` (issue 27) departs from `rigdata.toml` in exactly the cost
    filter's two sigmas, the distinctiveness maps and their gate."""
    diff, dense = _departures("rigdata-dense.toml")
    assert diff == {
        ("mvs", "sigma_spatial"),
        ("mvs", "sigma_range"),
        ("mvs", "distinctiveness"),
        ("confidence", "min_distinctiveness"),
    }
    assert dense["mvs"].sigma_spatial == 8 and dense["mvs"].sigma_range == 4
    assert dense["confidence"].min_distinctiveness == 0.15
