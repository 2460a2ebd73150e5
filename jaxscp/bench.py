"""`jaxscp bench`: throughput of the LQR Monte Carlo evaluator against numpy and a Python loop.

All three fly the paper scenario (planar box, y-wind |w| <= 1 m/s, drift) with LQR feedback,
20 sub-steps per interval and path clearance at every sub-step, in float64, in the same run.
Wind is sampled beforehand (its rate is a row of its own); JAX times exclude compilation.
The evaluator with continuous-time clearance (`rollout.evaluate`, exactness "verdicts", the
studies' default, and "all") is timed against itself with sampled clearance on the same winds
and chunks, with how many flights per 1e4 it re-examined and its largest correction.
The streamed brute force (`montecarlo.stream`) runs in one child process per sample count, so
each peak RSS (the child's own high-water mark, VmHWM) is comparable: memory flat in the
sample count, and its rollouts/s against the in-memory evaluator's.
Without --quick also the solver strategies: batched tracking-style SCP, and receding-horizon
SCP through the executors (a local process pool, a dask LocalCluster), each against cvxpy one
problem at a time in this process on the same winds.
"""

from __future__ import annotations

import json
import logging
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from jaxscp.config import Scenario, ScpConfig
from jaxscp.executor import Executor
from jaxscp.lqr import tracking_gains
from jaxscp.montecarlo import rollout
from jaxscp.simulate import substep_maps
from jaxscp.trajectory import Trajectory
from jaxscp.wind import WindSpec, sample_wind

log = logging.getLogger("jaxscp")
STUDY = Path(__file__).resolve().parent.parent / "studies" / "paper.toml"
COLUMNS = ["name", "value", "unit", "baseline", "baseline_value", "ratio"]


def _numpy_batched(scenario, maps, x_nom, u_nom, K, wind) -> np.ndarray:
    """Min path clearance (n,) with numpy, the batch axis leading, the generic matrices."""
    A, Bm, Bp, z, E = (np.asarray(a) for a in (maps.A, maps.B_minus, maps.B_plus, maps.z, maps.E))
    lo, hi = np.asarray(scenario.u_min), np.asarray(scenario.u_max)
    n, N, P, _ = wind.shape
    S = maps.n_substeps
    x = np.broadcast_to(x_nom[0], (n, 6)).copy()
    centers, radii = scenario.centers, scenario.radii
    best = np.full((n, len(radii)), np.inf)
    for k in range(N):
        du = -(x - x_nom[k]) @ K[k].T
        us, ue = np.clip(u_nom[k] + du, lo, hi), np.clip(u_nom[k + 1] + du, lo, hi)
        for j in range(S):
            ua, ub = us + (ue - us) * (j / S), us + (ue - us) * ((j + 1) / S)
            w = wind[:, k, j * P // S]
            x = x @ A.T + ua @ Bm.T + ub @ Bp.T + z + w @ E.T
            d = np.linalg.norm(x[:, None, :3] - centers, axis=-1)
            best = np.minimum(best, d)
    return np.min(best - radii, axis=1)


def _python_loop(scenario, maps, x_nom, u_nom, K, wind) -> np.ndarray:
    """Min path clearance (n,), one sample at a time."""
    A, Bm, Bp, z, E = (np.asarray(a) for a in (maps.A, maps.B_minus, maps.B_plus, maps.z, maps.E))
    lo, hi = np.asarray(scenario.u_min), np.asarray(scenario.u_max)
    n, N, P, _ = wind.shape
    S = maps.n_substeps
    out = np.empty(n)
    for i in range(n):
        x = x_nom[0].copy()
        best = np.inf
        for k in range(N):
            du = -K[k] @ (x - x_nom[k])
            us, ue = np.clip(u_nom[k] + du, lo, hi), np.clip(u_nom[k + 1] + du, lo, hi)
            for j in range(S):
                ua, ub = us + (ue - us) * (j / S), us + (ue - us) * ((j + 1) / S)
                x = A @ x + Bm @ ua + Bp @ ub + z + E @ wind[i, k, j * P // S]
                for c, r in zip(scenario.centers, scenario.radii):
                    best = min(best, float(np.linalg.norm(x[:3] - c)) - r)
        out[i] = best
    return out


def _jax_rate(
    plant, ref, policy, wind: jax.Array, chunk: int, repeats: int
) -> tuple[float, jax.Array]:
    """Best rollouts/s over `repeats` passes through `wind` in chunks (compiled beforehand),
    each chunk's sample axis sharded across the visible devices."""
    n = wind.shape[0]
    devices = jax.devices()
    if chunk % len(devices):
        devices = devices[:1]
    mesh = jax.sharding.Mesh(np.array(devices), ("samples",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("samples"))
    eta = jax.device_put(jnp.zeros((chunk, 6)), sharding)
    winds = [jax.device_put(wind[s : s + chunk], sharding) for s in range(0, n, chunk)]
    rollout.fly_batch(plant, ref, policy, winds[0], eta).fuel.block_until_ready()
    best, clear = 0.0, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        parts = []
        for w in winds:
            m = rollout.fly_batch(plant, ref, policy, w, eta)
            parts.append(m.min_clearance_path)
        clear = jnp.concatenate(parts)
        clear.block_until_ready()
        best = max(best, n / (time.perf_counter() - t0))
    return best, clear


def _evaluate_rates(
    plant, ref, policy, wind: jax.Array, chunk: int, repeats: int, modes: tuple[str, ...]
) -> tuple[dict[str, float], dict[str, np.ndarray], dict[str, int]]:
    """Best samples/s of `rollout.evaluate` per exactness mode over `repeats` interleaved passes
    through `wind` in chunks of `chunk` samples (all visible devices together; compiled
    beforehand), the min path clearance of each, and how many flights each re-examined."""
    n = wind.shape[0]
    if n % chunk or chunk % len(jax.devices()):
        raise ValueError("the bench's winds fill whole chunks, shared evenly by the devices")
    eta = jnp.zeros((chunk, 6))

    def batch(idx):
        return wind[idx[0] : idx[0] + len(idx)], eta[: len(idx)]

    chunk //= len(jax.devices())  # evaluate's chunk size is per device

    flights = {"lqr": (ref, policy, False)}
    clear, counts = {}, {}
    for mode in modes:  # compile, and the results
        report: dict[str, int] = {}
        m = rollout.evaluate(plant, flights, batch, n, chunk, exactness=mode, report=report)
        clear[mode], counts[mode] = m["lqr"]["min_clearance_path"], report.get("lqr", 0)
    best = dict.fromkeys(modes, 0.0)
    for _ in range(repeats):
        for mode in modes:
            t0 = time.perf_counter()
            rollout.evaluate(plant, flights, batch, n, chunk, exactness=mode)
            best[mode] = max(best[mode], n / (time.perf_counter() - t0))
    return best, clear, counts


def _exactness_rows(
    plant, ref, policy, wind: jax.Array, chunk: int, tag: str, every: bool = True
) -> list[tuple]:
    """Rows of the evaluator's throughput with continuous-time clearance against sampled, and
    with `every` the rate, host share and largest correction of exactness "all"."""
    modes = ("sampled", "verdicts", "all") if every else ("sampled", "verdicts")
    repeats = 5  # best of 5 interleaved passes per mode: the ratio is what is compared
    rates, clear, counts = _evaluate_rates(plant, ref, policy, wind, chunk, repeats, modes)
    base = rates["sampled"]
    name = f"lqr_evaluate_per_s_{tag}"
    rows = [(f"{name}_exact", rates["verdicts"], "samples/s", f"{name}_sampled", base)]
    if every:
        rows.append((f"{name}_exact_all", rates["all"], "samples/s", f"{name}_sampled", base))
    out = [(*r, r[1] / r[4]) for r in rows]
    per = 1e4 / len(wind)

    def row(what, value, unit):
        return (what, value, unit, "", np.nan, np.nan)

    out += [
        row(f"{name}_sampled", base, "samples/s"),
        row(f"exact_reexamined_per_1e4_{tag}", counts["verdicts"] * per, "flights"),
    ]
    if every:
        correction = float(np.max(clear["sampled"] - clear["all"]))
        out += [
            row(f"exact_all_host_per_1e4_{tag}", counts["all"] * per, "flights"),
            row(f"exact_max_correction_{tag}", correction, "m"),
        ]
    return out


def stream_child(n: int, chunk: int, nominal_npz: str) -> dict[str, float]:
    """In a fresh process: stream n LQR flights of the paper scenario through piecewise_interval
    y-wind (|w| <= 1 m/s) in chunks of `chunk` (one chunk first, to compile); returns the
    streamed samples/s, the collisions and this process's peak RSS (bytes)."""
    from jaxscp.montecarlo import stream
    from jaxscp.study import load_study

    study = load_study(STUDY)
    scenario = study.scenario
    data = np.load(nominal_npz)
    plant = rollout.make_plant(scenario, 20, (1,))
    ref = rollout.reference(scenario, data["x"], data["u"])
    src = rollout.PolicySource(scenario=scenario, lqr_gains=tracking_gains(scenario, study.lqr))
    flights = {"lqr": (ref, rollout.POLICIES["lqr"](src, jnp.float64), False)}
    spec = WindSpec(
        w_max=1.0, axes=(1,), n_intervals=scenario.n_intervals, n_substeps=20, dt=scenario.dt
    )
    key = jax.random.key(0)

    def batch(idx):
        return sample_wind(key, jnp.asarray(idx), "piecewise_interval", spec), jnp.zeros(
            (len(idx), 6)
        )

    stream.stream(plant, flights, batch, chunk, chunk)  # compile
    t0 = time.perf_counter()
    out = stream.stream(plant, flights, batch, n, chunk)["lqr"]
    rate = n / (time.perf_counter() - t0)
    return {
        "samples_per_s": rate,
        "collisions": int(out.summary.collisions),
        "peak_rss": _peak_rss(),
    }


def _peak_rss() -> int:
    """This process's peak resident set size in bytes: VmHWM of /proc/self/status (reset by
    exec), else getrusage (whose ru_maxrss Linux carries over from the forking parent)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024  # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux


_CHILD = (
    "import sys, json, jax; jax.config.update('jax_enable_x64', True); "
    "from jaxscp.bench import stream_child; "
    "print(json.dumps(stream_child(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3])))"
)


def _stream_rows(
    nominal: Trajectory,
    sizes: tuple[int, int],
    tags: tuple[str, str],
    chunk: int,
    evaluate_rate: tuple[str, float],
) -> list[tuple]:
    """Peak RSS of the streamed brute force at two sample counts, each in its own process, and
    its rollouts/s at the larger against the in-memory evaluator's (`evaluate_rate`)."""
    env = dict(os.environ)
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(name, "1")
    found = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "nominal.npz")
        np.savez(path, x=np.asarray(nominal.x), u=np.asarray(nominal.u))
        for n in sizes:
            done = subprocess.run(
                [sys.executable, "-c", _CHILD, str(n), str(chunk), path],
                capture_output=True,
                text=True,
                env=env,
                check=False,
            )
            if done.returncode:
                raise RuntimeError(
                    f"bench: streamed child ({n} samples) failed: {done.stderr[-2000:]}"
                )
            found[n] = json.loads(done.stdout.strip().splitlines()[-1])
    (small, large), (tag_small, tag_large) = sizes, tags
    mib = 2.0**20
    base = f"stream_peak_rss_mib_{tag_small}"
    rss_small, rss_large = found[small]["peak_rss"] / mib, found[large]["peak_rss"] / mib
    rate = found[large]["samples_per_s"]
    name, value = evaluate_rate
    return [
        (
            f"stream_peak_rss_mib_{tag_large}",
            rss_large,
            "MiB",
            base,
            rss_small,
            rss_large / rss_small,
        ),
        (base, rss_small, "MiB", "", np.nan, np.nan),
        (f"lqr_stream_per_s_{tag_large}", rate, "samples/s", name, value, rate / value),
        (
            f"lqr_stream_per_s_{tag_small}",
            found[small]["samples_per_s"],
            "samples/s",
            "",
            np.nan,
            np.nan,
        ),
    ]


def receding_bench_rows(
    scenario: Scenario,
    scp: ScpConfig,
    nominal: Trajectory,
    wind: np.ndarray,
    n_substeps: int,
    executors: dict[str, Executor],
    n_serial: int,
) -> list[tuple]:
    """Closed-loop `receding_scp` samples per second on each executor (row name -> executor;
    workers warmed up first: engines built, code compiled) through winds (n, N, P, 3), and of
    `closed_loop.fly(RecedingScp)` one flight after another in this process on the first
    `n_serial` of them (engine built beforehand); plus the largest difference between any
    executor's path clearances and the serial flights' (the flights are the same: 0)."""
    from jaxscp.montecarlo import receding
    from jaxscp.scp import ScpEngine

    wind = np.asarray(wind, dtype=np.float64)
    args = (scenario, scp, nominal)
    rates, metrics = {}, {}
    for name, ex in executors.items():
        warm = {f"warm{i}": wind[:1] for i in range(ex.n_workers)}  # a task per worker
        receding.evaluate(ex, *args, warm, n_substeps)
        t0 = time.perf_counter()
        m, _, _ = receding.evaluate(ex, *args, {"bench": wind}, n_substeps)
        rates[name] = len(wind) / (time.perf_counter() - t0)
        metrics[name] = m["bench"]

    engine = ScpEngine(scenario, scp)
    maps = substep_maps(scenario, n_substeps)
    expanded = np.repeat(wind[:n_serial], n_substeps // wind.shape[2], axis=2)
    receding.fly_receding(engine, nominal, expanded[0], maps)  # build the cvxpy problems
    t0 = time.perf_counter()
    flights = [receding.fly_receding(engine, nominal, w, maps) for w in expanded]
    serial_rate = n_serial / (time.perf_counter() - t0)
    serial, _ = receding.sample_metrics(scenario, flights)
    clear = serial["min_clearance_path"]
    diff = max(
        (
            float(np.max(np.abs(m["min_clearance_path"][:n_serial] - clear)))
            for m in metrics.values()
        ),
        default=0.0,
    )
    rows = [
        (name, r, "samples/s", "cvxpy_one_at_a_time", serial_rate, r / serial_rate)
        for name, r in rates.items()
    ]
    rows.append(
        ("cvxpy_one_at_a_time_receding_samples_per_s", serial_rate, "samples/s", "", np.nan, np.nan)
    )
    rows.append(("max_abs_diff_receding_scp_min_clearance", diff, "m", "", np.nan, np.nan))
    return rows


def _receding_rows(scenario, scp, nominal, wind, n_substeps) -> list[tuple]:
    """The receding-horizon rows: a local pool with a process per core and, with
    dask.distributed, a LocalCluster with as many single-threaded worker processes."""
    import contextlib

    import distributed

    from jaxscp.executor import DaskExecutor, LocalExecutor, cpu_count

    n = cpu_count()
    with contextlib.ExitStack() as stack:
        executors: dict[str, Executor] = {
            "receding_scp_samples_per_s": stack.enter_context(LocalExecutor(n))
        }
        cluster = stack.enter_context(
            distributed.LocalCluster(
                n_workers=n,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                silence_logs=logging.ERROR,
            )
        )
        executors[f"receding_scp_samples_per_s_dask_local_{n}"] = stack.enter_context(
            DaskExecutor(cluster.scheduler_address)
        )
        return receding_bench_rows(scenario, scp, nominal, wind, n_substeps, executors, 8)


def run_bench(results_root: Path, quick: bool) -> Path:
    """Measure and write results_root/bench/bench.csv; returns the folder."""
    from jaxscp.scp import ScpEngine
    from jaxscp.study import load_study, nominal_segment

    study = load_study(STUDY)
    scenario: Scenario = study.scenario
    nominal = ScpEngine(scenario, study.scp).solve(nominal_segment(scenario)).trajectory
    S = 20
    wind_axes = (1,)  # the paper's y-wind
    plant = rollout.make_plant(scenario, S, wind_axes)
    ref = rollout.reference(scenario, nominal.x, nominal.u)
    K = tracking_gains(scenario, study.lqr)
    policy = rollout.POLICIES["lqr"](
        rollout.PolicySource(scenario=scenario, lqr_gains=K), jnp.float64
    )
    maps = substep_maps(scenario, S)
    x_nom, u_nom = np.asarray(nominal.x), np.asarray(nominal.u)
    spec = WindSpec(
        w_max=1.0, axes=wind_axes, n_intervals=scenario.n_intervals, n_substeps=S, dt=scenario.dt
    )
    key = jax.random.key(0)
    small, large = (1_000, 4_000) if quick else (10_000, 1_000_000)
    chunk = small
    rows = []

    t0 = time.perf_counter()
    wind_large = jnp.concatenate(
        [
            sample_wind(key, jnp.arange(s, s + chunk), "piecewise_interval", spec)
            for s in range(0, large, chunk)
        ]
    )
    wind_large.block_until_ready()
    rows.append(("wind_samples_per_s_piecewise_interval", large / (time.perf_counter() - t0)))
    wind_sub = sample_wind(key, jnp.arange(small), "piecewise_substep", spec)

    rate_small, clear = _jax_rate(plant, ref, policy, wind_large[:small], small, 3)
    # 1e6 samples: chunks of `chunk` samples per device
    rate_large, _ = _jax_rate(plant, ref, policy, wind_large, chunk * len(jax.devices()), 2)
    rate_sub, clear_sub = _jax_rate(plant, ref, policy, wind_sub, small, 3)
    tag_small, tag_large = ("1e3", "4e3") if quick else ("1e4", "1e6")
    exact_rows = _exactness_rows(plant, ref, policy, wind_large[:small], small, tag_small)
    exact_rows += _exactness_rows(
        plant, ref, policy, wind_large, chunk * len(jax.devices()), tag_large, every=False
    )
    exact_rows += _exactness_rows(plant, ref, policy, wind_sub, small, f"{tag_small}_substep_wind")

    n_np = small
    w_np = np.asarray(wind_large[:n_np])
    t0 = time.perf_counter()
    clear_np = _numpy_batched(scenario, maps, x_nom, u_nom, K, w_np)
    numpy_rate = n_np / (time.perf_counter() - t0)
    n_py = 2 if quick else 20
    t0 = time.perf_counter()
    clear_py = _python_loop(scenario, maps, x_nom, u_nom, K, w_np[:n_py])
    python_rate = n_py / (time.perf_counter() - t0)
    agree_np = float(np.max(np.abs(clear_np - np.asarray(clear))))
    agree_py = float(np.max(np.abs(clear_py - np.asarray(clear)[:n_py])))
    clear_sub_np = _numpy_batched(scenario, maps, x_nom, u_nom, K, np.asarray(wind_sub[:50]))
    agree_sub = float(np.max(np.abs(clear_sub_np - np.asarray(clear_sub)[:50])))

    table = []
    baselines = {"numpy_batched": numpy_rate, "python_loop": python_rate}
    measures = {
        f"lqr_rollouts_per_s_{tag_small}": rate_small,
        f"lqr_rollouts_per_s_{tag_large}": rate_large,
        f"lqr_rollouts_per_s_{tag_small}_substep_wind": rate_sub,
    }
    for name, value in measures.items():
        for base, base_value in baselines.items():
            table.append((name, value, "rollouts/s", base, base_value, value / base_value))
    for base, base_value in baselines.items():
        table.append((f"{base}_rollouts_per_s", base_value, "rollouts/s", "", np.nan, np.nan))
    for name, value in rows:
        table.append((name, value, "samples/s", "", np.nan, np.nan))
    table.extend(exact_rows)
    # streamed brute force: peak RSS flat in the sample count, each size in its own process
    sizes, tags = (
        ((1_000, 20_000), ("1e3", "2e4")) if quick else ((100_000, 10_000_000), ("1e5", "1e7"))
    )
    evaluated = next(r for r in exact_rows if r[0] == f"lqr_evaluate_per_s_{tag_large}_exact")
    table.extend(_stream_rows(nominal, sizes, tags, chunk, (evaluated[0], evaluated[1])))
    if not quick:  # batched tracking-style SCP against cvxpy one problem at a time
        from jaxscp.batched.bench import tracking_bench_rows

        tracking_rows = tracking_bench_rows(
            scenario, study.scp, nominal, 10_000, n_substeps=S, n_cvxpy=10
        )
        for r in tracking_rows:
            table.append(
                (r["name"], r["value"], r["unit"], r["baseline"], r["baseline_value"], r["ratio"])
            )
            table.append(
                ("tracking_scp_margin_ok_share", r["ok_share"], "fraction", "", np.nan, np.nan)
            )
        from jaxscp.batched.bench import receding_bench_rows as batched_receding_rows

        table.extend(batched_receding_rows(scenario, study.scp, nominal, 64, n_substeps=S))
        # receding-horizon SCP through the executors, the LQR rows' first winds
        table.extend(_receding_rows(scenario, study.scp, nominal, np.asarray(wind_large[:32]), S))
    table.append(("max_abs_diff_numpy_min_clearance", agree_np, "m", "", np.nan, np.nan))
    table.append(("max_abs_diff_python_min_clearance", agree_py, "m", "", np.nan, np.nan))
    table.append(("max_abs_diff_numpy_min_clearance_substep", agree_sub, "m", "", np.nan, np.nan))
    folder = Path(results_root) / "bench"
    folder.mkdir(parents=True, exist_ok=True)
    frame = pd.DataFrame(table, columns=COLUMNS)
    frame.to_csv(folder / "bench.csv", index=False, float_format="%.6g")
    for row in table:
        log.info("bench: %s = %.4g %s (baseline %s)", row[0], row[1], row[2], row[3] or "-")
    receding_diff = [r[1] for r in table if r[0] == "max_abs_diff_receding_scp_min_clearance"]
    worst = max(agree_np, agree_py, agree_sub, *receding_diff)
    if worst > 1e-8:
        raise RuntimeError(f"bench: implementations disagree by {worst:.3g} m")
    return folder
