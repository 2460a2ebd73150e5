"""The `jaxscp` command line."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

RESULTS = Path("results")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxscp", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a study file into results/<name>/")
    run.add_argument("study", type=Path)
    run.add_argument("--results", type=Path, default=RESULTS, help="results root folder")
    run.add_argument("--samples-csv", action="store_true", help="also write per-sample rows")
    run.add_argument("--no-progress", action="store_true", help="hide progress bars")
    run.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="dask.distributed scheduler for the strategies run through an executor "
        "(receding_scp); overrides the study's montecarlo.scheduler",
    )
    bench = sub.add_parser("bench", help="measure throughput into results/bench/bench.csv")
    bench.add_argument("--results", type=Path, default=RESULTS)
    bench.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke run")
    report = sub.add_parser(
        "report", help="rewrite a document's marked tables from the result CSVs"
    )
    report.add_argument("document", type=Path, nargs="?", default=Path("README.md"))
    report.add_argument("--results", type=Path, default=RESULTS)
    return parser


def _one_host_device_per_core() -> None:
    """Expose one XLA host device per CPU core (unless the user chose), so the Monte Carlo
    evaluator can shard its sample axis across the cores; accelerators are unaffected."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags and "jax" not in sys.modules:
        count = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}"


def _compilation_cache(jax) -> None:
    """Keep compiled XLA programs between runs (a study's second run skips most compilation):
    in $JAXSCP_CACHE_DIR, else $XDG_CACHE_HOME/jaxscp/xla (~/.cache/jaxscp/xla);
    JAXSCP_CACHE_DIR=off disables it, and a JAX_COMPILATION_CACHE_DIR of the user's wins."""
    folder = os.environ.get("JAXSCP_CACHE_DIR")
    if folder == "off" or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    if not folder:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        folder = os.path.join(base, "jaxscp", "xla")
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    logging.getLogger("distributed").setLevel(logging.WARNING)  # its connection chatter
    if args.command == "report":  # reads CSVs only: no JAX set-up needed
        from jaxscp.report import refresh

        try:
            done = refresh(args.document, args.results)
        except (OSError, ValueError) as err:
            print(f"jaxscp: error: {err}", file=sys.stderr)
            return 2
        print(f"updated {', '.join(done) or 'no tables'} in {args.document}")
        return 0
    _one_host_device_per_core()
    import jax

    jax.config.update("jax_enable_x64", True)
    _compilation_cache(jax)
    from jaxscp.config import ConfigError
    from jaxscp.scp import ScpError
    from jaxscp.study import RunOptions, StudyFailed, load_study, run_study

    try:
        if args.command == "run":
            study = load_study(args.study)
            options = RunOptions(
                samples_csv=args.samples_csv,
                progress=not args.no_progress,
                scheduler=args.scheduler,
            )
            folder = run_study(study, args.results, options)
            print(f"wrote {folder}")
        elif args.command == "bench":
            from jaxscp.bench import run_bench

            folder = run_bench(args.results, quick=args.quick)
            print(f"wrote {folder}")
    except (ConfigError, StudyFailed, ScpError) as err:
        print(f"jaxscp: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
