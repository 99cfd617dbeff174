"""``benchmarks/whatif_compare.py``: its per-sample sums pool to ``pdpp-eval``'s what-if figures
(the evaluator's own accumulator, an independent path), and a model compared with itself has a
difference of exactly 0 in every resample."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from node_support import save_tiny_model

from pdpp_ros.evaluate.evaluation import EvalConfig, evaluate
from pdpp_ros.model.pdpp import load_model
from pdpp_ros.schema import DataConfig, ShardDataset, write_shards
from pdpp_ros.sim import generate_samples

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import whatif_compare  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def cf_data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cf")
    write_shards(list(generate_samples(16, seed=5, counterfactuals=3)), root, DataConfig(), shard_size=8)
    return root


def test_per_sample_sums_pool_to_the_evaluators_whatif_figures(cf_data, tmp_path) -> None:
    path = save_tiny_model(tmp_path / "m.pt", seed=1)
    data = ShardDataset(cf_data)
    terms = whatif_compare.per_sample_terms(path, data, batch_size=5)
    assert terms.shape == (16, 4) and (terms[:, 1] > 0).sum() >= 3  # several samples with reactions
    re_ratio, k_ratio = whatif_compare.ratios(terms.sum(0))
    ref = evaluate(load_model(path), data, EvalConfig(batch_size=7), progress=False).whatif
    assert re_ratio == pytest.approx(ref["RE_ratio"], rel=1e-6)
    assert k_ratio == pytest.approx(ref["cf_minADE_kcf_reacting"] / ref["cf_minADE_kfac_reacting"], rel=1e-6)


def test_a_model_against_itself_differs_by_exactly_nothing(cf_data, tmp_path, capsys) -> None:
    a = save_tiny_model(tmp_path / "a.pt", seed=1)
    b = save_tiny_model(tmp_path / "b.pt", seed=2)
    argv = ["--data", str(cf_data), "--resamples", "50", "--threads", "1", str(a), str(a), str(b)]
    assert whatif_compare.main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    same, other = lines[3].split(), lines[4].split()
    assert same[2:5] == ["+0.000", "[+0.000,", "+0.000]"] and same[6:9] == ["+0.000", "[+0.000,", "+0.000]"]
    lo, hi = float(other[3].strip("[,")), float(other[4].strip("]"))
    assert lo <= float(other[2]) <= hi and lo < hi
    assert np.isfinite(float(other[1]))
