"""The folder of compiled cvxpy problems: a hit is the problem a compilation makes."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest

from jaxscp import cvxpy_cache
from jaxscp.scp import CANON_BACKEND, ConvexSubproblem, straight_line
from jaxscp.study import nominal_segment

ROOT = Path(__file__).parent.parent


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A fresh cache folder for the test; returns the folder the files go to."""
    monkeypatch.setenv("JAXSCP_CACHE_DIR", str(tmp_path))
    return tmp_path / "cvxpy"


def _nominal_subproblem(paper, config=None) -> ConvexSubproblem:
    return ConvexSubproblem(paper.scenario, config or paper.scp, 20, 0, True, True, "hard")


def _solve_first_iteration(paper, sub: ConvexSubproblem):
    segment = nominal_segment(paper.scenario)
    sub.load(sub.lower(segment, straight_line(segment, paper.scenario)))
    status, _ = sub.solve()
    return status, np.array(sub.X.value), np.array(sub.U.value), sub.problem.value


def test_a_hit_is_loaded_not_compiled_and_solves_to_the_same_bits(paper, cache, compilations):
    built = _nominal_subproblem(paper)
    assert len(compilations) == 1 and len(list(cache.glob("*.pkl"))) == 1
    loaded = _nominal_subproblem(paper)
    assert len(compilations) == 1  # the second came from the file
    assert loaded.problem is not built.problem
    # The handles are the loaded problem's own Variables and Parameters.
    assert any(v is loaded.X for v in loaded.problem.variables())
    assert any(p is loaded.x_init for p in loaded.problem.parameters())
    assert not any(v is built.X for v in loaded.problem.variables())
    first, second = _solve_first_iteration(paper, built), _solve_first_iteration(paper, loaded)
    assert first[0] == second[0] == "optimal"
    for a, b in zip(first[1:], second[1:]):
        np.testing.assert_array_equal(a, b)
    assert len(compilations) == 1  # solving a loaded problem compiles nothing either


def test_without_a_folder_nothing_is_kept_and_the_solve_is_the_same(paper, cache, monkeypatch):
    kept = _solve_first_iteration(paper, _nominal_subproblem(paper))
    monkeypatch.setenv("JAXSCP_CACHE_DIR", "off")
    assert cvxpy_cache.folder() is None
    plain = _solve_first_iteration(paper, _nominal_subproblem(paper))
    for a, b in zip(kept, plain):
        np.testing.assert_array_equal(a, b)
    monkeypatch.delenv("JAXSCP_CACHE_DIR")
    assert cvxpy_cache.folder() is None


def _key(problem: cp.Problem) -> str:
    return cvxpy_cache.fingerprint(problem, solver="CLARABEL", canon_backend=CANON_BACKEND, opts={})


def test_the_fingerprint_tells_apart_what_compilation_reads(paper):
    base = _key(_nominal_subproblem(paper).problem)
    assert _key(_nominal_subproblem(paper).problem) == base  # rebuilt: the same problem
    heavier = dataclasses.replace(paper.scp, w_fuel=paper.scp.w_fuel * (1 + 2**-40))
    assert _key(_nominal_subproblem(paper, heavier).problem) != base  # a constant's last bits
    problem = _nominal_subproblem(paper).problem
    assert cvxpy_cache.fingerprint(problem, solver="ECOS", canon_backend=None, opts={}) != base
    assert cvxpy_cache.fingerprint(problem, solver="CLARABEL", canon_backend="SCIPY", opts={}) != (
        base
    )
    assert _key(ConvexSubproblem(paper.scenario, paper.scp, 19, 0, True, True, "hard").problem) != (
        base
    )


def test_the_fingerprint_reads_creation_order_and_sharing_not_values():
    def build(swap: bool, share: bool, value: float):
        x, y = (cp.Variable(2), cp.Variable(2))[:: -1 if swap else 1]
        p = cp.Parameter(2, value=np.full(2, value))
        big = np.arange(400.0).reshape(20, 20)
        other = big if share else big.copy()
        M = cp.Variable((20, 20))
        cost = cp.sum_squares(x - p) + cp.sum(y) + cp.sum(cp.multiply(big, M))
        return _key(cp.Problem(cp.Minimize(cost), [y >= 0, cp.multiply(other, M) <= 1]))

    base = build(False, True, 1.0)
    assert build(False, True, 2.0) == base  # a Parameter's value is not compiled
    assert build(True, True, 1.0) != base  # variables created in the other order
    assert build(False, False, 1.0) != base  # an equal copy of a constant is not shared


def test_the_fingerprint_is_the_same_in_another_process(paper):
    script = (
        "from pathlib import Path\n"
        "from jaxscp.study import load_study\n"
        "from jaxscp.scp import ConvexSubproblem, CANON_BACKEND\n"
        "from jaxscp.cvxpy_cache import fingerprint\n"
        "import cvxpy as cp\n"
        "cp.Variable(7); cp.Parameter(3)  # other ids than this process's\n"
        "s = load_study(Path('studies/paper.toml'))\n"
        "p = ConvexSubproblem(s.scenario, s.scp, 20, 0, True, True, 'hard').problem\n"
        "print(fingerprint(p, solver='CLARABEL', canon_backend=CANON_BACKEND, opts={}))\n"
    )
    env = dict(os.environ, JAXSCP_CACHE_DIR="off")
    done = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == _key(_nominal_subproblem(paper).problem)


def test_an_unreadable_file_is_a_miss_and_is_replaced(paper, cache, compilations):
    _nominal_subproblem(paper)
    (path,) = cache.glob("*.pkl")
    path.write_bytes(path.read_bytes()[:1000])  # truncated, as by a crash while copying
    again = _nominal_subproblem(paper)
    assert len(compilations) == 2
    assert _solve_first_iteration(paper, again)[0] == "optimal"
    _nominal_subproblem(paper)
    assert len(compilations) == 2  # the rewritten file is whole


def test_an_unwritable_folder_only_loses_the_cache(paper, tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("JAXSCP_CACHE_DIR", str(blocker))  # <file>/cvxpy cannot be made
    sub = _nominal_subproblem(paper)
    assert _solve_first_iteration(paper, sub)[0] == "optimal"


def test_a_problem_without_a_stable_description_is_compiled_every_time(cache, compilations):
    x = cp.Variable()
    p = cp.CallbackParam(lambda: 2.0)
    problem, _ = cvxpy_cache.compiled(
        cp.Problem(cp.Minimize(cp.square(x - p))), x, solver="CLARABEL"
    )
    problem.solve(solver="CLARABEL")
    assert len(compilations) == 1 and abs(x.value - 2.0) < 1e-6
    assert not cache.exists() or not list(cache.glob("*.pkl"))


def test_the_folder_keeps_the_most_recently_used_under_its_bound(cache, monkeypatch):
    def problem(i: int) -> cp.Problem:
        x = cp.Variable(3)
        return cp.Problem(cp.Minimize(cp.sum_squares(x - i)))

    paths = []
    for i in range(3):
        cvxpy_cache.compiled(problem(i), None, solver="CLARABEL")
        (new,) = set(cache.glob("*.pkl")) - set(paths)
        paths.append(new)
        os.utime(new, (1000.0 + i, 1000.0 + i))  # distinct use times, oldest first
    size = paths[0].stat().st_size
    cvxpy_cache.compiled(problem(0), None, solver="CLARABEL")  # a hit: now the latest used
    monkeypatch.setattr(cvxpy_cache, "MAX_BYTES", 2 * size + size // 2)
    cvxpy_cache.compiled(problem(3), None, solver="CLARABEL")
    kept = set(cache.glob("*.pkl"))
    assert paths[0] in kept and paths[1] not in kept and paths[2] not in kept
    assert len(kept) == 2
