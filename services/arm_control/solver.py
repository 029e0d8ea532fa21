"""One arm's solver: IPOPT or Gauss-Newton SQP (sqpmethod + qrqp), optionally compiled to C.

Joint limits and the per-tick velocity bounds are simple bounds on x, so the NLP has no
general constraints; the solver returns q. Compiled solvers are cached on disk under
``<cache_dir>/<key>/`` (key: the problem structure, the model numbers and the solver options)
and built at most once per machine, whatever the number of tests or processes.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from bunny.compiled import (
    BuildError,
    CFunction,
    compile_cached,
    compiler,
    default_cache_dir,
    function_source,
    library_path,
)
from bunny.sched import lower_this_thread

from .objective import Problem

log = logging.getLogger("bunny.arm-control.solver")


@dataclass(frozen=True)
class SolveOutput:
    q_rad: np.ndarray
    iterations: int  # -1 where the compiled solver does not report them
    success: bool
    solve_s: float
    cost: float


#: IPOPT options for a tiny (7 variables, bounds only), warm-started problem solved at 90 Hz.
#: ``mu_strategy=adaptive`` converges in fewer iterations than monotone from a warm primal point;
#: warm-starting the bound multipliers (``warm_start_init_point``) with small pushes keeps IPOPT
#: from moving x0 = q_prev back into the interior every tick. ``calc_lam_p=False``: the
#: parameter multipliers are never used and cost a gradient w.r.t. all ~100 parameters per solve.
IPOPT_OPTIONS: dict = {
    "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
    "ipopt.acceptable_tol": 1e-4, "ipopt.acceptable_iter": 2,
    "ipopt.mu_strategy": "adaptive",
    "ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-6,
    "ipopt.warm_start_mult_bound_push": 1e-6, "ipopt.warm_start_slack_bound_push": 1e-6,
    "ipopt.linear_solver": "mumps",
    "calc_lam_p": False, "error_on_fail": False,
}
#: Extra options merged last (the benchmark uses it to compare settings).
IPOPT_EXTRA: dict = {}
#: The NLP callbacks IPOPT calls, generated to one C library (``nlp`` and ``nlp_grad``: the loader
#: needs them at init; whether IPOPT evaluates nlp_grad per solve with calc_lam_p=False is not measured).
IPOPT_CALLBACKS = ("nlp", "nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l", "nlp_grad")
#: Bumped when what goes into a compiled library changes (part of the cache key).
CODEGEN_VERSION = 4  # 4: the hands' shorter hinge with the other arm, none between them


class NlpSolver:
    """``solve(q0, lbx, ubx, p)`` for one :class:`Problem`.

    ``codegen``: gauss_newton generates the whole SQP solver to C; ipopt generates the NLP
    callbacks (cost, gradient, constraint Jacobian, Gauss-Newton or exact Hessian) to C and runs
    IPOPT itself from the wheel on the compiled library. Without a C compiler both fall back to
    the SX virtual machine (``self.compiled`` says which one runs). ``background``: a library not
    yet in the cache is built in a thread while the uncompiled solver runs, and replaces it when
    ready (a fresh install starts at once; the next start is compiled from the first tick).
    ``build_after``: that build first (a solver the pipeline needs less, built once the one it
    needs more is done, rather than beside it on the same cores).
    """

    def __init__(self, problem: Problem, *, kind: str, max_iter: int, tol: float,
                 codegen: bool, cache_dir: Path | None, key: str, background: bool = False,
                 build_after: threading.Thread | None = None) -> None:
        if kind == "gauss_newton" and not problem.least_squares:
            raise ValueError("gauss_newton needs the least-squares forms (ik_form=squared, collision_form=hinge)")
        self.kind = kind
        self.compiled = False
        nlp = {"x": problem.x, "p": problem.p, "f": problem.f}
        lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", 0)
        gn_hess = ca.Function("nlp_hess_l", [problem.x, problem.p, lam_f, lam_g],
                              [lam_f * problem.H_gn], ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
        self._compiled: CFunction | None = None
        cache = cache_dir or default_cache_dir("arm-control")
        if kind == "ipopt":
            opts = {**IPOPT_OPTIONS, "ipopt.max_iter": max_iter, "ipopt.tol": tol, **IPOPT_EXTRA}
            sx_opts = dict(opts)
            if problem.least_squares:  # Gauss-Newton Hessian: cheaper and better behaved than exact
                sx_opts["hess_lag"] = ca.Function(
                    "nlp_hess_l", [problem.x, problem.p, lam_f, lam_g], [ca.triu(lam_f * problem.H_gn)],
                    ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
            self._solver = ca.nlpsol("arm_ipopt", "ipopt", nlp, sx_opts)
            self._ipopt_opts = opts
            source: Callable[[ca.Function, Path], None] = _ipopt_callbacks_source
        elif kind == "gauss_newton":
            opts = {"hess_lag": gn_hess, "qpsol": "qrqp", "max_iter": max_iter, "tol_pr": tol,
                    "tol_du": tol, "print_header": False, "print_iteration": False,
                    "print_status": False, "print_time": False, "error_on_fail": False,
                    "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                                      "error_on_fail": False}}
            self._solver = ca.nlpsol("arm_gn", "sqpmethod", nlp, opts)
            source = function_source
        else:
            raise ValueError(f"unknown solver kind {kind!r} (gauss_newton, ipopt)")
        self._f = ca.Function("cost", [problem.x, problem.p], [problem.f])
        self._lam_x: np.ndarray | None = None
        self.builder: threading.Thread | None = None
        if codegen:
            if background and not library_path(cache, key).exists() and compiler() is not None:
                self.builder = threading.Thread(target=self._build_in_background,
                                                args=(key, cache, source, build_after),
                                                daemon=True, name=f"build-{self._solver.name()}")
                self.builder.start()
            else:
                self._use(compile_cached(self._solver, key, cache, source))

    def _use(self, lib: Path | None) -> None:
        """Switch to the compiled library (None: stay uncompiled)."""
        if lib is None:
            return
        if self.kind == "ipopt":
            # nlpsol on a library: IPOPT looks its callbacks up by name (nlp_f, nlp_hess_l, …)
            self._solver = ca.nlpsol("arm_ipopt_c", "ipopt", str(lib), self._ipopt_opts)
        else:
            try:
                self._compiled = CFunction.load(self._solver, lib)
            except BuildError:  # a library that does not fit (a stale cache): never call it
                log.exception("not using %s: it stays uncompiled (delete the file to rebuild it)", lib)
                return
        self.compiled = True

    def _build_in_background(self, key: str, cache: Path, source: Callable[[ca.Function, Path], None],
                             after: threading.Thread | None) -> None:
        lower_this_thread()  # seconds of code generation: not at the service's real-time priority
        if after is not None:
            after.join()
        t0 = time.monotonic()
        try:
            self._use(compile_cached(self._solver, key, cache, source))
        except Exception:  # the uncompiled solver keeps running: slower, not less safe
            log.exception("building %s in the background failed: it stays uncompiled", self._solver.name())
            return
        log.info("%s: switched to the compiled solver (built in %.0f s)", self._solver.name(), time.monotonic() - t0)

    def solve(self, q0: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, p: np.ndarray) -> SolveOutput:
        t0 = time.perf_counter()
        compiled, solver = self._compiled, self._solver  # (a background build may swap them)
        if compiled is not None:
            x, f, *_ = compiled(q0, p, lbx, ubx)
            solve_s = time.perf_counter() - t0
            q = x.ravel()
            return SolveOutput(q, -1, bool(np.all(np.isfinite(q))), solve_s, float(f[0, 0]))
        args = {"x0": q0, "p": p, "lbx": lbx, "ubx": ubx}
        if self.kind == "ipopt" and self._lam_x is not None:
            args["lam_x0"] = self._lam_x
        out = solver(**args)
        solve_s = time.perf_counter() - t0
        stats = solver.stats()
        q = np.asarray(out["x"]).ravel()
        if self.kind == "ipopt":
            lam = np.asarray(out["lam_x"]).ravel()
            self._lam_x = lam if np.all(np.isfinite(lam)) else None  # next tick's warm start
        iters = int(stats.get("iter_count", stats.get("iterations", {}).get("iter", [-1])[-1]
                              if isinstance(stats.get("iterations"), dict) else -1))
        return SolveOutput(q, iters, bool(stats.get("success", False)), solve_s, float(out["f"]))

    def cost(self, q: np.ndarray, p: np.ndarray) -> float:
        return float(self._f(q, p))


def _ipopt_callbacks_source(solver: ca.Function, c_file: Path) -> None:
    """IPOPT's callbacks of an SX ``nlpsol`` as one C file (the solver itself stays in the wheel)."""
    cg = ca.CodeGenerator(c_file.name, {"with_header": False})
    for name in IPOPT_CALLBACKS:
        cg.add(solver.oracle() if name == "nlp" else solver.get_function(name))
    cg.generate(f"{c_file.parent}{os.sep}")
