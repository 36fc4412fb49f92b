"""``rigdata bench real`` on the real pair (opencv-doc's Aloe), small: the table, the targets of
issues 9 and 27, and the reliability diagram with its picture."""

from __future__ import annotations

import pytest

from rigdata.bench.real import DATA, bench_real


@pytest.mark.skipif(not (DATA / "aloeGT.png").is_file(), reason="needs opencv-doc's sample data")
def test_bench_real_reports_the_reliability_of_c(tmp_path):
    lines: list[str] = []
    res = bench_real(tmp_path / "R", scale=0.2, echo=lines.append)
    rel = res["reliability"]
    assert len(rel["bins"]) == 10 and 0 <= rel["max_gap"] <= 1 and 0 <= rel["ece"] <= rel["max_gap"]
    shares = sum(b["share_of_pixels"] for b in rel["bins"])
    assert abs(shares - 1) < 1e-6  # every pixel with truth is in a bin (no estimate: C = 0)
    assert {"c05_density_ge_0.60", "c05_bad2_le_1pct", "reliability_within_5_points"} <= set(
        res["targets"]
    )
    assert (tmp_path / "R/reliability.png").stat().st_size > 1000
    assert any(line.startswith("reliability: largest gap") for line in lines)
