"""One arm's solver: IPOPT or Gauss-Newton SQP (sqpmethod + qrqp), optionally compiled to C.

Joint limits and the per-tick velocity bounds are simple bounds on x, so the NLP has no
general constraints; the solver returns q. Compiled solvers are cached on disk under
``<cache_dir>/<key>/`` (key: the problem structure, the model numbers and the solver options)
and built at most once per machine, whatever the number of tests or processes.
"""

from __future__ import annotations

import fcntl
import logging
import os
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from .objective import Problem

log = logging.getLogger("bunny.arm-control.solver")


class SolverBuildError(RuntimeError):
    """A solver could not be generated or compiled (the message says which step)."""


def default_cache_dir() -> Path:
    base = os.environ.get("BUNNY_CACHE_DIR")
    root = Path(base) if base else Path.home() / ".cache" / "bunny"
    return root / "arm-control"


@dataclass(frozen=True)
class SolveOutput:
    q_rad: np.ndarray
    iterations: int  # -1 where the compiled solver does not report them
    success: bool
    solve_s: float
    cost: float


IPOPT_EXTRA: dict = {}


class NlpSolver:
    """``solve(q0, lbx, ubx, p)`` for one :class:`Problem`."""

    def __init__(self, problem: Problem, *, kind: str, max_iter: int, tol: float,
                 codegen: bool, cache_dir: Path | None, key: str) -> None:
        if kind == "gauss_newton" and not problem.least_squares:
            raise ValueError("gauss_newton needs the least-squares forms (ik_form=squared, collision_form=hinge)")
        self.kind = kind
        self.codegen = codegen and kind == "gauss_newton"
        nlp = {"x": problem.x, "p": problem.p, "f": problem.f}
        lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", 0)
        gn_hess = ca.Function("nlp_hess_l", [problem.x, problem.p, lam_f, lam_g],
                              [lam_f * problem.H_gn], ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
        if kind == "ipopt":
            opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                    "ipopt.max_iter": max_iter, "ipopt.tol": tol, "ipopt.acceptable_tol": 1e-4,
                    "ipopt.warm_start_init_point": "no", "ipopt.mu_strategy": "adaptive",
                    "error_on_fail": False, **IPOPT_EXTRA}
            if problem.least_squares:  # Gauss-Newton Hessian: cheaper and better behaved than exact
                opts["hess_lag"] = ca.Function(
                    "nlp_hess_l", [problem.x, problem.p, lam_f, lam_g], [ca.triu(lam_f * problem.H_gn)],
                    ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
            self._solver = ca.nlpsol("arm_ipopt", "ipopt", nlp, opts)
        elif kind == "gauss_newton":
            opts = {"hess_lag": gn_hess, "qpsol": "qrqp", "max_iter": max_iter, "tol_pr": tol,
                    "tol_du": tol, "print_header": False, "print_iteration": False,
                    "print_status": False, "print_time": False, "error_on_fail": False,
                    "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                                      "error_on_fail": False}}
            self._solver = ca.nlpsol("arm_gn", "sqpmethod", nlp, opts)
        else:
            raise ValueError(f"unknown solver kind {kind!r} (gauss_newton, ipopt)")
        self._f = ca.Function("cost", [problem.x, problem.p], [problem.f])
        self._compiled: ca.Function | None = None
        if self.codegen:
            self._compiled = compile_cached(self._solver, key, cache_dir or default_cache_dir())

    def solve(self, q0: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, p: np.ndarray) -> SolveOutput:
        t0 = time.perf_counter()
        if self._compiled is not None:
            out = self._compiled(x0=q0, p=p, lbx=lbx, ubx=ubx)
            solve_s = time.perf_counter() - t0
            q = np.asarray(out["x"]).ravel()
            return SolveOutput(q, -1, bool(np.all(np.isfinite(q))), solve_s, float(out["f"]))
        out = self._solver(x0=q0, p=p, lbx=lbx, ubx=ubx)
        solve_s = time.perf_counter() - t0
        stats = self._solver.stats()
        q = np.asarray(out["x"]).ravel()
        iters = int(stats.get("iter_count", stats.get("iterations", {}).get("iter", [-1])[-1]
                              if isinstance(stats.get("iterations"), dict) else -1))
        return SolveOutput(q, iters, bool(stats.get("success", False)), solve_s, float(out["f"]))

    def cost(self, q: np.ndarray, p: np.ndarray) -> float:
        return float(self._f(q, p))


def compile_cached(solver: ca.Function, key: str, cache_dir: Path) -> ca.Function:
    """Generate ``solver`` to C, compile it with gcc once per key, load it (a file lock keeps
    parallel builders from racing)."""
    folder = cache_dir / key
    lib = folder / "solver.so"
    if not lib.exists():
        folder.mkdir(parents=True, exist_ok=True)
        with open(folder / ".lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not lib.exists():
                _build(solver, folder, lib)
    try:
        return ca.external(solver.name(), str(lib))
    except RuntimeError as exc:
        raise SolverBuildError(f"cannot load {lib}: {exc}") from exc


def _build(solver: ca.Function, folder: Path, lib: Path) -> None:
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise SolverBuildError("no C compiler (gcc/cc) on PATH: set solver.codegen=false")
    t0 = time.monotonic()
    src = folder / "solver.c"
    tmp = folder / f"solver.{os.getpid()}.so"
    cwd = os.getcwd()
    try:
        os.chdir(folder)  # casadi writes generated files relative to the working directory
        solver.generate("solver.c", {"with_header": False})
    finally:
        os.chdir(cwd)
    cmd = [cc, "-O2", "-fPIC", "-shared", "-o", str(tmp), str(src), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SolverBuildError(f"gcc failed on {src}: {proc.stderr[-2000:]}")
    os.replace(tmp, lib)  # atomic: a reader never sees a half-written library
    log.info("compiled %s in %.1f s", lib, time.monotonic() - t0)
