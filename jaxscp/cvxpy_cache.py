"""cvxpy problems compiled once per machine: a folder of canonicalised DPP problems.

cvxpy compiles a DPP problem (its reduction chain down to the solver's parametrised cone
program) on the first solve; later solves only apply new Parameter values. For the receding
strategies that compilation is most of a flight (one problem per horizon length, 0.1-0.2 s
each against ~10 ms a solve), and it is the same in every run. `compiled` keeps the compiled
problem on disk under a fingerprint of the problem itself (its expression tree: atoms and
their data, shapes, constants' values, leaves' attributes and creation order, which nodes and
large constants are shared) and of the
cvxpy, numpy and scipy versions, the solver, the canonicalisation backend and the solver
options: a hit is the problem a compilation makes, so every solve is the same bits, and a
change to any of them is a miss. A file that cannot be read is a miss; a folder that cannot
be written only loses the cache.

The folder is $JAXSCP_CACHE_DIR/cvxpy (the CLI sets JAXSCP_CACHE_DIR, default ~/.cache/jaxscp);
unset or "off": nothing is kept, and the library writes nothing of its own accord. The folder
is kept under MAX_BYTES, the least recently used files removed first.
"""

from __future__ import annotations

import hashlib
import logging
import numbers
import os
import pickle
import tempfile
from pathlib import Path
from typing import Any, TypeVar

import cvxpy as cp
import numpy as np
import scipy
import scipy.sparse as sp
from cvxpy.constraints.constraint import Constraint
from cvxpy.expressions.constants.constant import Constant
from cvxpy.expressions.expression import Expression
from cvxpy.expressions.leaf import Leaf

try:  # constants up to this size are told apart by value in cvxpy's subexpression sharing
    from cvxpy.reductions.subexpr_cache import _CONSTANT_VALUE_HASH_MAX_SIZE as _KEYED_BY_VALUE
except ImportError:  # another cvxpy: every constant's identity is part of the fingerprint
    _KEYED_BY_VALUE = -1

log = logging.getLogger(__name__)

FORMAT = 1  # bump when the file's layout changes
MAX_BYTES = 1 << 30
T = TypeVar("T")


class Unfingerprintable(ValueError):
    """The problem holds data with no stable description (a callback parameter, say)."""


def folder() -> Path | None:
    """The cache folder, or None when $JAXSCP_CACHE_DIR is unset or "off"."""
    root = os.environ.get("JAXSCP_CACHE_DIR", "")
    return None if root in ("", "off") else Path(root) / "cvxpy"


def compiled(
    problem: cp.Problem,
    handles: T,
    *,
    solver: str,
    canon_backend: str | None = None,
    solver_opts: dict | None = None,
) -> tuple[cp.Problem, T]:
    """`problem` compiled for `solver` as `problem.solve(solver=solver,
    canon_backend=canon_backend, **solver_opts)` would compile it, with `handles` (any
    picklable structure of its Variables and Parameters): the pair loaded from the cache
    folder when this problem was compiled before, else `problem` itself, compiled now (and
    stored when there is a folder)."""
    place = folder()
    key = None
    if place is not None:
        try:
            key = fingerprint(problem, solver=solver, canon_backend=canon_backend, opts=solver_opts)
        except Unfingerprintable as why:
            log.debug("cvxpy cache: not kept (%s)", why)
        else:
            found = _load(place / f"{key}.pkl", key)
            if found is not None:
                log.debug("cvxpy cache: loaded %s", key)
                return found
    problem.get_problem_data(solver, canon_backend=canon_backend, solver_opts=solver_opts)
    log.debug("cvxpy cache: compiled %s", key or "a problem not kept")
    if key is not None:
        _store(place, key, (problem, handles))
    return problem, handles


def fingerprint(
    problem: cp.Problem, *, solver: str, canon_backend: str | None, opts: dict | None
) -> str:
    """A digest of everything cvxpy's compilation of `problem` reads."""
    # A Variable's, Parameter's or constraint's id stands for the rank of its creation among
    # the problem's objects: the digest is the same in any process, and still tells apart
    # problems built in another order.
    objects = [*problem.variables(), *problem.parameters(), *problem.constraints]
    walk = _Walk({i: r for r, i in enumerate(sorted({o.id for o in objects}))})
    walk.emit(FORMAT, cp.__version__, np.__version__, scipy.__version__, solver.upper())
    walk.emit(canon_backend, walk.token(opts or {}), type(problem.objective).__name__)
    walk.node(problem.objective.args[0])
    for constraint in problem.constraints:
        walk.node(constraint)
    return walk.digest.hexdigest()


class _Walk:
    """An expression tree's description, depth first, fed to a SHA-256 digest. A node met
    again (cvxpy trees share subexpressions) is a reference to its first visit."""

    def __init__(self, rank: dict[int, int]):
        self.digest = hashlib.sha256()
        self.rank = rank
        self.seen: dict[int, int] = {}  # id(node) -> its number, in the order met
        self.aliases: dict[tuple, int] = {}  # large constants' arrays, numbered as met

    def emit(self, *parts: Any) -> None:
        self.digest.update(repr(parts).encode())
        self.digest.update(b"\0")

    def node(self, node: Expression | Constraint) -> None:
        if id(node) in self.seen:
            self.emit("ref", self.seen[id(node)])
            return
        self.seen[id(node)] = len(self.seen)
        kind = (type(node).__module__ + "." + type(node).__qualname__, tuple(node.shape))
        if isinstance(node, Constraint):
            own = node.id  # get_data() holds the constraint's id (and e.g. an axis)
            data = [("id", self.identity(d)) if d is own else d for d in node.get_data()]
            self.emit(*kind, self.identity(node.id), self.token(data))
        elif isinstance(node, Constant):
            value = node.value
            if (value.nnz if sp.issparse(value) else np.size(value)) > _KEYED_BY_VALUE:
                # cvxpy shares the canonicalisation of a large constant met twice only when
                # it is the same object (a node met again here) or a copy of the same array
                source = getattr(node, "_value_source_id", None)
                self.emit("arrays", self.alias(("value", id(value))), self.alias(source))
            self.emit(*kind, self.token(value))
            return
        elif isinstance(node, Leaf):  # a Variable or Parameter: never its value
            self.emit(*kind, self.identity(node.id), self.token(node.attributes))
            return
        else:
            self.emit(*kind, self.token(node.get_data()), len(node.args))
        for arg in node.args:
            self.node(arg)

    def identity(self, id: int) -> tuple[str, int]:
        """A Variable's, Parameter's or constraint's id as its rank (one outside the problem's
        lists, in a Variable's bounds say, numbered after them as met)."""
        return ("rank", self.rank.setdefault(id, len(self.rank)))

    def alias(self, key: Any) -> tuple[str, int]:
        return ("alias", self.aliases.setdefault(key, len(self.aliases)))

    def token(self, obj: Any) -> Any:
        """A stable description of an atom's or leaf's datum."""
        if obj is None or isinstance(obj, (numbers.Number, str, np.generic)):
            return (type(obj).__name__, repr(obj))
        if isinstance(obj, np.ndarray):
            data = np.ascontiguousarray(obj)
            digest = hashlib.sha256(data.tobytes()).hexdigest()
            return ("ndarray", data.dtype.str, data.shape, digest)
        if sp.issparse(obj):
            csr = sp.csr_array(obj, copy=True)
            csr.sum_duplicates()
            csr.sort_indices()
            return ("sparse", csr.shape, *map(self.token, (csr.data, csr.indices, csr.indptr)))
        if isinstance(obj, slice):
            return ("slice", *map(self.token, (obj.start, obj.stop, obj.step)))
        if isinstance(obj, (list, tuple)):
            return (type(obj).__name__, *map(self.token, obj))
        if isinstance(obj, dict):
            return ("dict", *((repr(k), self.token(v)) for k, v in sorted(obj.items())))
        if isinstance(obj, Expression):
            self.node(obj)
            return ("expression", self.seen[id(obj)])
        raise Unfingerprintable(f"no stable description of a {type(obj).__name__}")


def _load(path: Path, key: str) -> tuple[cp.Problem, Any] | None:
    try:
        with path.open("rb") as f:
            fmt, stored_key, problem, handles = pickle.load(f)
    except FileNotFoundError:
        return None
    except Exception as why:  # a truncated or foreign file: compile afresh, overwrite it
        log.debug("cvxpy cache: %s unreadable (%s)", path.name, why)
        return None
    if fmt != FORMAT or stored_key != key:
        return None
    try:
        os.utime(path)  # recently used: kept the longest
    except OSError:
        pass
    return problem, handles


def _store(place: Path, key: str, entry: tuple[cp.Problem, Any]) -> None:
    try:
        place.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=place, suffix=".tmp", delete=False) as f:
            try:
                pickle.dump((FORMAT, key, *entry), f, protocol=pickle.HIGHEST_PROTOCOL)
            except BaseException:
                os.unlink(f.name)
                raise
        os.replace(f.name, place / f"{key}.pkl")  # whole or absent, for concurrent readers
        _trim(place)
    except (OSError, pickle.PicklingError, TypeError, AttributeError) as why:
        log.debug("cvxpy cache: %s not stored (%s)", key, why)


def _trim(place: Path) -> None:
    """Remove the least recently used files until the folder is under MAX_BYTES."""
    files = []
    for path in place.glob("*.pkl"):
        try:
            st = path.stat()
        except FileNotFoundError:  # removed by another process meanwhile
            continue
        files.append((st.st_mtime, st.st_size, path))
    total = sum(size for _, size, _ in files)
    for _, size, path in sorted(files):
        if total <= MAX_BYTES:
            break
        path.unlink(missing_ok=True)
        total -= size
