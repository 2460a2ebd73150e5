import pandas as pd

from jaxscp.bench import COLUMNS, run_bench


def test_bench_quick_writes_the_table(tmp_path):
    folder = run_bench(tmp_path, quick=True)
    frame = pd.read_csv(folder / "bench.csv")
    assert list(frame.columns) == COLUMNS
    measures = frame[frame["baseline"].notna()]
    assert set(measures["baseline"]) == {"numpy_batched", "python_loop"}
    assert {"lqr_rollouts_per_s_1e3", "lqr_rollouts_per_s_4e3"} <= set(measures["name"])
    assert (measures["value"] > 0).all() and (measures["ratio"] > 0).all()
    ratio = measures["value"] / measures["baseline_value"]
    assert ((ratio - measures["ratio"]).abs() <= 1e-4 * ratio).all()
    agree = frame[frame["name"].str.startswith("max_abs_diff")]
    assert len(agree) == 3 and (agree["value"] < 1e-8).all()
