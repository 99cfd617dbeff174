"""The ablation runner at a micro budget: real data, real Stage 1 / denoiser / Stage 2 runs, the
component ladder's tables in the paper's layout, and the cache that makes a rerun free."""

from __future__ import annotations

import re

from pdpp_ros.train import ablations

MICRO = ablations.Budget("micro", 32, 8, 1, 1, 1, 1, 1e-3, 16)


def test_component_ladder_trains_every_row_and_writes_the_tables(tmp_path) -> None:
    work, out = tmp_path / "work", tmp_path / "ABLATIONS.md"
    runner = ablations.AblationRunner(MICRO, work, progress=False, log=lambda *_: None)
    text = ablations.write_report(runner, ["components"], out, "python -m pdpp_ros.train.ablations --test")
    assert out.read_text(encoding="utf-8") == text
    assert "Budget `micro`: 32 training / 8 validation samples" in text
    assert "### Table III: main components" in text
    rows = {}
    for label in (
        "ParkDiffusion†",
        "+ JS",
        "+ JS + SGD",
        "+ JS + SGD + CKD",
        "+ JS + SGD + CKD, refined at inference",
    ):
        line = next(ln for ln in text.splitlines() if ln.startswith(f"| {label} |"))
        rows[label] = [float(x.strip("* ")) for x in line.split("|")[2:-1]]
        assert len(rows[label]) == 5  # minADE, minFDE, minMR, minOR, mAP
    assert rows["+ JS"] != rows["+ JS + SGD"] != rows["+ JS + SGD + CKD"]  # three distinct trainings
    assert all(0.0 <= v <= 1.0 for r in rows.values() for v in r[2:])
    assert "Counterfactual futures" in text and "alternative goal as query" in text
    # Every training and evaluation is cached: a second report retrains nothing.
    trained = sorted(p.name for p in work.glob("stage2_*.pt") if ".last" not in p.name)
    assert len(trained) == 3
    again = ablations.AblationRunner(MICRO, work, progress=False, log=lambda *_: None)
    text2 = ablations.write_report(again, ["components"], out, "python -m pdpp_ros.train.ablations --test")
    assert again.timings == {} and re.sub(r"\n- .*", "", text2) == re.sub(r"\n- .*", "", text)
