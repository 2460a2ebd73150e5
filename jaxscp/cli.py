"""The `jaxscp` command line: robust SCP trajectory planning for a quadrotor under wind, and a
JAX Monte Carlo evaluator of how robust each strategy is."""

from __future__ import annotations

import _thread
import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from types import FrameType, ModuleType
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from jaxscp.study import Study

RESULTS = Path("results")
EPILOG = (
    "A study is a TOML file (see studies/ and `jaxscp schema`); "
    "`jaxscp COMMAND --help` describes each command."
)


class CliError(Exception):
    """Bad input the command reports as one line, `jaxscp: error: ...`, with exit status 2."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM, raised in the main thread so that every `finally` block runs."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@dataclass
class _Session:
    """What one `main` call shares with its signal handler, log handler and warning hook."""

    signum: int | None = None  # the first SIGINT / SIGTERM received
    redeliver: bool = False  # the interrupt was swallowed and is being raised again
    seen: set[tuple[str, str]] = field(default_factory=set)  # lines already written


def _version() -> str:
    try:
        return metadata.version("jaxscp")
    except metadata.PackageNotFoundError:  # pragma: no cover - run from a bare source tree
        return "unknown"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxscp", description=__doc__, epilog=EPILOG)
    parser.add_argument(
        "--version", action="version", version=f"jaxscp {_version()}", help="print the version"
    )
    sub = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", title="commands", help="one of:"
    )
    results_help = "results root folder (default: %(default)s)"

    run = sub.add_parser(
        "run",
        help="run a study into RESULTS/<name>/",
        description="Run a study: the nominal SCP, then each section table it has "
        "(strategies, funnel, montecarlo), into RESULTS/<name>/. The folder is written to a "
        "temporary folder and renamed when complete: an interrupted or failed run leaves the "
        "previous results as they were (a failed run keeps its partial output in "
        "RESULTS/<name>.failed/).",
    )
    run.add_argument("study", type=Path, help="study TOML file, e.g. studies/paper.toml")
    run.add_argument(
        "--results",
        type=Path,
        default=RESULTS,
        help="results root folder: the study writes RESULTS/<name>/ (default: %(default)s)",
    )
    run.add_argument(
        "--samples-csv",
        action="store_true",
        help="also write the Monte Carlo evaluation's per-sample rows (large files)",
    )
    run.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    run.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="print only warnings and errors on stderr (implies --no-progress)",
    )
    run.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="dask.distributed scheduler that flies the Monte Carlo's chunks of samples "
        "(every strategy); overrides the study's montecarlo.scheduler",
    )

    check = sub.add_parser(
        "check",
        help="load and validate studies without running them",
        description="Load and validate each study file as `jaxscp run` would, without running "
        "it: prints `ok: <name>` and the section tables it has, or one error line per file "
        "(exit status 2).",
    )
    check.add_argument(
        "study", type=Path, nargs="+", help="study TOML file(s), e.g. studies/paper.toml"
    )
    check.add_argument(
        "--strategies",
        action="store_true",
        help="also print the strategies each section flies (jaxscp.registry): their family and, "
        "in the Monte Carlo, how it flies them (policy, batched, executor)",
    )

    schema = sub.add_parser(
        "schema",
        help="print every study table and key: type, default and meaning",
        description="Print the reference of the study file: every table, and every key's type, "
        "default and meaning (units first), generated from the configuration dataclasses.",
    )
    schema.add_argument(
        "table", nargs="?", help="print only this table, e.g. scp or scenario.obstacles"
    )
    schema.add_argument(
        "--markdown",
        action="store_true",
        help="print the whole reference as Markdown (what docs/reference.md holds)",
    )

    replay = sub.add_parser(
        "replay",
        help="fly one Monte Carlo sample again and write its path",
        description="Fly one sample of a study's Monte Carlo again, as the run flew it (the "
        "same winds, chunks and devices, so its metrics equal the run's bit for bit), and "
        "write RESULTS/<name>/replays/<strategy>_<class>_<sample>/: replay.json (the "
        "metrics), path.csv, wind.csv and path.png. The study must have run.",
    )
    replay.add_argument("study", type=Path, help="study TOML file, e.g. studies/montecarlo.toml")
    replay.add_argument(
        "--strategy", required=True, help="a strategy of the study's Monte Carlo, or funnel_check"
    )
    replay.add_argument("--wind-class", required=True, help="one of the study's wind classes")
    replay.add_argument(
        "--sample",
        required=True,
        help="the sample number (0-based, as in samples.csv), or 'adversarial' for a "
        "linear strategy's worst case from the gradient search",
    )
    replay.add_argument("--results", type=Path, default=RESULTS, help=results_help)
    replay.add_argument(
        "-q", "--quiet", action="store_true", help="print only warnings and errors on stderr"
    )

    figures = sub.add_parser(
        "figures",
        help="redraw a Monte Carlo result folder's figures from its recorded flights",
        description="Redraw the Monte Carlo figures of a result folder (RESULTS/<name>/) from "
        "the flights and histograms its run recorded (flights.npz) and the scenario its "
        "manifest.json records: no flight, no solver. Each figure is drawn into a temporary "
        "folder and then replaces its old file in FOLDER/figures/; the other figures there "
        "(the nominal's, the funnel's) are kept.",
    )
    figures.add_argument("folder", type=Path, help="result folder, e.g. results/montecarlo")
    figures.add_argument(
        "-q", "--quiet", action="store_true", help="print only warnings and errors on stderr"
    )

    bench = sub.add_parser(
        "bench",
        help="measure throughput into RESULTS/bench/bench.csv",
        description="Measure rollouts and closed-loop samples per second against their "
        "baselines, into RESULTS/bench/bench.csv.",
    )
    bench.add_argument("--results", type=Path, default=RESULTS, help=results_help)
    bench.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke run")
    bench.add_argument(
        "--latency",
        action="store_true",
        help="measure the start-up instead: whole `jaxscp run studies/nominal.toml` processes "
        "(wall time, imports, XLA compilations) into RESULTS/bench/latency.csv",
    )

    report = sub.add_parser(
        "report",
        help="rewrite a document's marked tables from the result CSVs",
        description="Rewrite the tables between <!-- NAME --> and <!-- /NAME --> markers of a "
        "Markdown document from the CSV files under RESULTS.",
    )
    report.add_argument(
        "document",
        type=Path,
        nargs="?",
        default=Path("README.md"),
        help="Markdown document with table markers (default: %(default)s)",
    )
    report.add_argument("--results", type=Path, default=RESULTS, help=results_help)
    return parser


# ----------------------------------------------------------------------------------------------
# What the process prints: jaxscp's own lines only.


def _first_line(text: object) -> str:
    return (str(text).strip().splitlines() or [""])[0]


class _LineFormatter(logging.Formatter):
    """jaxscp's records as `jaxscp: message`; another library's as one line naming it."""

    def format(self, record: logging.LogRecord) -> str:
        if _own(record):
            return f"jaxscp: {record.getMessage()}"
        level = record.levelname.lower()
        return f"jaxscp: {level}: {record.name}: {_first_line(record.getMessage())}"


def _own(record: logging.LogRecord) -> bool:
    return record.name == "jaxscp" or record.name.startswith("jaxscp.")


class _LineFilter(logging.Filter):
    """Every jaxscp record; other libraries' warnings and errors once each (their info and
    debug chatter, JAX's platform probing say, not at all); nothing once interrupted."""

    def __init__(self, session: _Session) -> None:
        super().__init__()
        self.session = session

    def filter(self, record: logging.LogRecord) -> bool:
        if self.session.signum is not None:
            return False
        if _own(record):
            return True
        if record.levelno < logging.WARNING:
            return False
        key = (record.name, _first_line(record.getMessage()))
        if key in self.session.seen:
            return False
        self.session.seen.add(key)
        return True


@contextlib.contextmanager
def _stderr_lines(session: _Session, quiet: bool = False) -> Iterator[None]:
    """Log jaxscp's records (info and up; warnings and up when `quiet`) to stderr as
    `jaxscp: ...` lines, unless the application calling `main` has configured logging."""
    root, own = logging.getLogger(), logging.getLogger("jaxscp")
    if root.handlers:
        yield
        return
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_LineFormatter())
    handler.addFilter(_LineFilter(session))
    level = own.level
    root.addHandler(handler)
    own.setLevel(logging.WARNING if quiet else logging.INFO)
    try:
        yield
    finally:
        root.removeHandler(handler)
        own.setLevel(level)


@contextlib.contextmanager
def _warning_lines(session: _Session) -> Iterator[None]:
    """Python warnings that reach the command (a study records those of its run in its
    manifest) as one `jaxscp: warning (Category): message` line each, without source lines."""
    log = logging.getLogger("jaxscp")
    previous = warnings.showwarning

    def show(
        message: Warning | str,
        category: type[Warning],
        filename: str,
        lineno: int,
        file: object = None,
        line: str | None = None,
    ) -> None:
        key = (category.__name__, _first_line(message))
        if session.signum is None and key not in session.seen:
            session.seen.add(key)
            log.warning("warning (%s): %s", *key)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous


# ----------------------------------------------------------------------------------------------
# Interrupts.


def _stop_workers() -> None:
    """Terminate this process's multiprocessing children (the local pool's workers), so that
    closing the pool does not wait for their tasks to finish."""
    mp = sys.modules.get("multiprocessing")
    if mp is None:
        return
    for child in mp.active_children():
        with contextlib.suppress(OSError):
            child.terminate()


def _later(signum: int) -> None:
    """Run the signal's handler again in the main thread, soon (from another thread, so that
    it runs in the main thread's own code, not in the hook or the frame that calls this)."""

    def deliver() -> None:
        time.sleep(0.01)
        _thread.interrupt_main(signum)

    threading.Thread(target=deliver, daemon=True).start()


def _launching_a_process(frame: FrameType | None) -> bool:
    """Whether `frame` is inside multiprocessing's `Process.start`: an exception there could
    leave a worker half-launched, unknown to `_stop_workers` and reading a closed pipe."""
    while frame is not None:
        code = frame.f_code
        if code.co_name == "start" and Path(code.co_filename).parts[-2:] == (
            "multiprocessing",
            "process.py",
        ):
            return True
        frame = frame.f_back
    return False


def _exit_status(signum: int) -> int:
    return 128 + signum


@contextlib.contextmanager
def _interrupts(session: _Session) -> Iterator[None]:
    """SIGINT and SIGTERM raise `Interrupted` in the main thread, so that a study removes its
    temporary folder; a second signal during that cleanup exits at once. An `Interrupted`
    that lands where Python only reports exceptions (a gc callback, a `__del__`) is raised
    again; what other threads report after the interrupt is its consequence, not printed."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        if session.signum is not None and not session.redeliver:
            name = signal.Signals(signum).name
            os.write(2, f"jaxscp: interrupted again ({name}), exiting now\n".encode())
            os._exit(_exit_status(session.signum))
        session.signum = session.signum or signum
        session.redeliver = False
        if _launching_a_process(frame):  # once it is launched, it is stopped with the others
            session.redeliver = True
            _later(session.signum)
            return
        _stop_workers()
        raise Interrupted(session.signum)

    def unraisable(args: sys.UnraisableHookArgs) -> None:
        if isinstance(args.exc_value, Interrupted) and session.signum is not None:
            session.redeliver = True  # raised again by the handler, outside this hook
            _later(session.signum)
        elif session.signum is None:
            previous_unraisable(args)

    def thread_exception(args: threading.ExceptHookArgs) -> None:
        if session.signum is None:
            previous_thread_hook(args)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    previous_unraisable, previous_thread_hook = sys.unraisablehook, threading.excepthook
    sys.unraisablehook, threading.excepthook = unraisable, thread_exception
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        sys.unraisablehook, threading.excepthook = previous_unraisable, previous_thread_hook


# ----------------------------------------------------------------------------------------------
# Set-up and commands.


BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def single_threaded_blas() -> None:
    """One BLAS thread (unless the user chose), set before numpy loads its BLAS: a threaded
    BLAS rounds differently with the thread count, so solver results would depend on the
    machine's cores and differ between this process and its pool or dask workers (which run
    single-threaded). The parallelism is across processes and XLA devices instead."""
    if "numpy" in sys.modules:
        return
    for name in BLAS_THREADS:
        os.environ.setdefault(name, "1")


def _one_host_device_per_core() -> None:
    """Expose one XLA host device per CPU core (unless the user chose), so the Monte Carlo
    evaluator can shard its sample axis across the cores; accelerators are unaffected."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags and "jax" not in sys.modules:
        count = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}"


def cache_root() -> str | None:
    """Where the CLI keeps what it compiled: $JAXSCP_CACHE_DIR, else $XDG_CACHE_HOME/jaxscp
    (~/.cache/jaxscp); None with JAXSCP_CACHE_DIR=off."""
    root = os.environ.get("JAXSCP_CACHE_DIR")
    if root == "off":
        return None
    if root:
        return root
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxscp")


def _use_cvxpy_cache() -> None:
    """Compiled cvxpy problems kept in <cache root>/cvxpy (`jaxscp.cvxpy_cache`): the root is
    exported as JAXSCP_CACHE_DIR, where the library and the processes it starts read it."""
    os.environ["JAXSCP_CACHE_DIR"] = cache_root() or "off"


def _compilation_cache(jax: ModuleType) -> None:
    """Keep compiled XLA programs between runs (a study's second run skips most compilation)
    in <cache root>/xla; a JAX_COMPILATION_CACHE_DIR of the user's wins."""
    root = cache_root()
    if root is None or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    jax.config.update("jax_compilation_cache_dir", os.path.join(root, "xla"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


def _configure_jax(jax: ModuleType) -> None:
    jax.config.update("jax_enable_x64", True)
    _compilation_cache(jax)


def _set_up_jax() -> None:
    """The cvxpy cache; float64, one host device per core and the compilation cache, applied
    when JAX is first imported: a command or study that computes nothing with JAX (a
    nominal-only study, say) never loads it. JAX picks its platform as usual (JAX_PLATFORMS,
    else an accelerator when its plugin is installed, else the CPU); its probing of absent
    platforms logs at info level, which the command does not print."""
    from jaxscp.deferred import import_cvxpy, on_jax_import

    _one_host_device_per_core()
    _use_cvxpy_cache()
    on_jax_import(_configure_jax)
    import_cvxpy()


def os_error_text(err: OSError) -> str:
    """An OSError as `path: cause` (both paths of a rename), or its text when it names none."""
    cause = err.strerror or _first_line(err) or type(err).__name__
    paths = [str(p) for p in (err.filename, err.filename2) if p is not None]
    return f"{' -> '.join(paths)}: {cause}" if paths else cause


def check_results_root(root: Path) -> None:
    """CliError naming `root` unless it is a writable folder or can be created as one."""
    probe = root
    while not probe.exists():
        if probe.is_symlink():
            raise CliError(f"--results {root}: {probe} is a broken symbolic link")
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        where = "" if probe == root else f"{probe} "
        raise CliError(f"--results {root}: {where}is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        where = "" if probe == root else f"{probe} "
        raise CliError(f"--results {root}: {where}is not writable (permission denied)")


def _load(path: Path) -> Study:
    """The study at `path`, as `jaxscp run` reads it."""
    from jaxscp.study import load_study

    if path.is_dir():
        raise CliError(f"{path}: is a folder, not a study TOML file (e.g. studies/paper.toml)")
    try:
        return load_study(path)
    except UnicodeDecodeError as err:
        raise CliError(f"{path}: not UTF-8 text ({err.reason} at byte {err.start})") from None


def _sample_number(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise CliError(f"--sample: a sample number or 'adversarial', got {text!r}") from None


def _redraw_figures(folder: Path) -> list[Path]:
    """Redraw a Monte Carlo result folder's figures (`montecarlo.figures.draw`) into a
    temporary folder beside them, then move each over its old file in folder/figures: an
    interrupted or failed redraw leaves every figure whole. Returns their paths."""
    import shutil
    import tempfile
    import zipfile

    from jaxscp.montecarlo import figures

    if not folder.is_dir():
        what = "is a file" if folder.exists() else "no such folder"
        raise CliError(f"{folder}: {what}, not a Monte Carlo result folder")
    for name in (figures.FILE, "manifest.json"):
        if not (folder / name).is_file():
            raise CliError(
                f"{folder}: not a Monte Carlo result folder (no {name}; `jaxscp run` writes one "
                "for a study with a [montecarlo] table)"
            )
    tmp = Path(tempfile.mkdtemp(prefix=".figures-", dir=folder))
    try:
        for name in (figures.FILE, "manifest.json"):
            shutil.copyfile(folder / name, tmp / name)
        try:
            drawn = figures.draw(tmp)
        except (KeyError, ValueError, zipfile.BadZipFile) as err:
            raise CliError(f"{folder}: cannot read its recorded figures data ({err})") from None
        target = folder / "figures"
        target.mkdir(exist_ok=True)
        written = []
        for path in drawn:
            os.replace(path, target / path.name)
            written.append(target / path.name)
        return written
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _check(paths: list[Path], strategies: bool = False) -> int:
    """`ok: <name> (...)` per valid study, with `strategies` a line per section that flies
    strategies; one error line per invalid one (status 2)."""
    from jaxscp import registry
    from jaxscp.config import ConfigError

    status = 0
    for path in paths:
        try:
            study = _load(path)
        except (ConfigError, CliError) as err:
            print(f"jaxscp: error: {err}", file=sys.stderr)
            status = 2
            continue
        except OSError as err:
            print(f"jaxscp: error: {os_error_text(err)}", file=sys.stderr)
            status = 2
            continue
        sections = ", ".join(study.sections) or "none"
        print(f"ok: {study.name} ({path}; sections: {sections})")
        if strategies:
            for section, names in registry.chosen(study.sections).items():
                described = ", ".join(registry.describe(n, section) for n in names)
                print(f"  {section}: {described}")
    return status


def _command(args: argparse.Namespace) -> int:
    """Run the parsed command; raises CliError or OSError for bad input."""
    if args.command == "report":  # reads CSVs only: no JAX set-up needed
        from jaxscp.report import refresh

        try:
            done = refresh(args.document, args.results)
        except ValueError as err:
            raise CliError(str(err)) from None
        print(f"updated {', '.join(done) or 'no tables'} in {args.document}")
        return 0
    if args.command == "bench" and args.latency:  # times other processes: no set-up here
        from jaxscp.latency import run_latency_bench

        check_results_root(args.results)
        folder = run_latency_bench(args.results, repeats=1 if args.quick else 3)
        print(f"wrote {folder / 'latency.csv'}")
        return 0
    _set_up_jax()
    from jaxscp import schema
    from jaxscp.config import ConfigError
    from jaxscp.scp import ScpError
    from jaxscp.study import RunOptions, StudyFailed, run_study, start_worker

    try:
        if args.command == "check":
            return _check(args.study, args.strategies)
        if args.command == "schema":
            if args.markdown:
                print(schema.markdown(), end="")
            else:
                print(schema.text([schema.find(args.table)] if args.table else None), end="")
        elif args.command == "run":
            # The process for the strategies' flights imports while this one loads the study.
            with start_worker(args.study) or contextlib.nullcontext() as worker:
                study = _load(args.study)
                check_results_root(args.results)
                options = RunOptions(
                    samples_csv=args.samples_csv,
                    progress=not (args.no_progress or args.quiet),
                    scheduler=args.scheduler,
                    background=True,
                    worker=worker,
                )
                folder = run_study(study, args.results, options)
            print(f"wrote {folder}")
        elif args.command == "replay":
            from jaxscp.montecarlo.replay import ADVERSARIAL, write_replay

            study = _load(args.study)
            sample = args.sample if args.sample == ADVERSARIAL else _sample_number(args.sample)
            folder = write_replay(study, args.results, args.strategy, args.wind_class, sample)
            print(f"wrote {folder}")
        elif args.command == "figures":
            written = _redraw_figures(args.folder)
            print(f"wrote {len(written)} figures into {args.folder / 'figures'}")
        elif args.command == "bench":
            from jaxscp.bench import run_bench

            check_results_root(args.results)
            folder = run_bench(args.results, quick=args.quick)
            print(f"wrote {folder}")
    except (ConfigError, StudyFailed, ScpError, schema.SchemaError) as err:
        raise CliError(str(err)) from None
    return 0


def _silence_stdout() -> None:
    """After a closed pipe (`jaxscp schema | head`): drop what is still buffered for stdout."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 2 bad input or a failed study,
    130 / 143 interrupted by SIGINT / SIGTERM)."""
    args = _parser().parse_args(argv)
    single_threaded_blas()
    session = _Session()
    quiet = getattr(args, "quiet", False)
    with _interrupts(session), _stderr_lines(session, quiet), _warning_lines(session):
        try:
            return _command(args)
        except BaseException as err:
            if session.signum is None and not isinstance(err, KeyboardInterrupt):
                if isinstance(err, BrokenPipeError):
                    _silence_stdout()
                    return 1
                if isinstance(err, CliError):
                    print(f"jaxscp: error: {err}", file=sys.stderr)
                    return 2
                if isinstance(err, OSError):
                    print(f"jaxscp: error: {os_error_text(err)}", file=sys.stderr)
                    return 2
                raise
            # Interrupted, or whatever the interrupt turned into on its way up.
            signum = session.signum or signal.SIGINT
            session.signum = signum
            print(f"jaxscp: interrupted ({signal.Signals(signum).name})", file=sys.stderr)
            return _exit_status(signum)


if __name__ == "__main__":
    sys.exit(main())
