import numpy as np
import pandas as pd
import pytest

from jaxscp.bench import COLUMNS, run_bench


@pytest.mark.slow  # every bench phase compiled once: about 80 s on 2 cores
def test_bench_quick_writes_the_table(tmp_path):
    folder = run_bench(tmp_path, quick=True)
    frame = pd.read_csv(folder / "bench.csv")
    assert list(frame.columns) == COLUMNS
    measures = frame[frame["baseline"].notna()]
    rollouts = measures[measures["unit"] == "rollouts/s"]
    assert set(rollouts["baseline"]) == {"numpy_batched", "python_loop"}
    assert {"lqr_rollouts_per_s_1e3", "lqr_rollouts_per_s_4e3"} <= set(rollouts["name"])
    assert (measures["value"] > 0).all() and (measures["ratio"] > 0).all()
    ratio = measures["value"] / measures["baseline_value"]
    assert ((ratio - measures["ratio"]).abs() <= 1e-4 * ratio).all()
    agree = frame[frame["name"].str.startswith("max_abs_diff")]
    assert len(agree) == 3 and (agree["value"] < 1e-8).all()

    # the evaluator with continuous-time clearance against itself with sampled clearance
    values = dict(zip(frame["name"], frame["value"]))
    large = measures[measures["baseline"] == "lqr_evaluate_per_s_4e3_sampled"]
    assert list(large["name"]) == ["lqr_evaluate_per_s_4e3_exact"]
    assert 0 <= values["exact_reexamined_per_1e4_4e3"] <= 1e4
    for tag in ("1e3", "1e3_substep_wind"):
        base = f"lqr_evaluate_per_s_{tag}_sampled"
        rows = measures[measures["baseline"] == base]
        assert set(rows["name"]) == {f"lqr_evaluate_per_s_{tag}_exact", f"{base[:-8]}_exact_all"}
        assert np.allclose(rows["baseline_value"], values[base])
        # the sampled minimum overstates the continuous one somewhere, never understates it
        assert 0 < values[f"exact_max_correction_{tag}"] < 0.1
        assert 0 <= values[f"exact_reexamined_per_1e4_{tag}"] <= 1e4
