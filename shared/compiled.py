"""Generated and hand-written C, compiled once per machine and called on numpy buffers.

CasADi functions (arm-control's solvers and kinematics, hand-retarget's objective) and our own C
files (arm-control's distances) are compiled with gcc into ``<cache_dir>/<key>/solver-<flags>.so``,
keyed by what the library depends on, built at most once per machine whatever the number of
tests or processes, and loaded with ctypes (:class:`CFunction`). Without a C compiler callers run
uncompiled (slower, the same results).

    lib = compile_cached(fn, key, default_cache_dir("hand-retarget"))   # None: no compiler
    f = CFunction.load(fn, lib)
    value, grad = f(x, p)
"""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import logging
import os
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from bunny.errors import BunnyError
from bunny.sched import run_at_normal_priority

log = logging.getLogger("bunny.compiled")


class BuildError(BunnyError, RuntimeError):
    """A library could not be generated, compiled or loaded (the message says which step)."""


#: gcc's flags for every library (a change builds every library anew: they name its file).
#: ``-fno-semantic-interposition``: CasADi's generated helpers (``casadi_sq``, ``casadi_fmax``, ...)
#: are global functions, which gcc may not inline in ``-fPIC`` code (another library could
#: interpose them): every x² was a call through the PLT. With it the arm's compiled solve took
#: 0.27-0.31 ms instead of 0.51-0.53 (``bench_arm_control``'s trajectory, full objective, GN-C).
CFLAGS = ("-O2", "-fPIC", "-fno-semantic-interposition")
_LIBRARY = f"solver-{hashlib.sha256(' '.join(CFLAGS).encode()).hexdigest()[:8]}.so"


def library_path(cache_dir: Path, key: str) -> Path:
    """Where the library of ``key`` is (or will be) in ``cache_dir``."""
    return cache_dir / key / _LIBRARY


def default_cache_dir(component: str) -> Path:
    """``$BUNNY_CACHE_DIR/<component>`` (default ``~/.cache/bunny/<component>``)."""
    base = os.environ.get("BUNNY_CACHE_DIR")
    root = Path(base) if base else Path.home() / ".cache" / "bunny"
    return root / component


def function_source(fn: ca.Function, c_file: Path) -> None:
    """``fn`` alone as one C file. (Sources are written into their folder by prefix, never by
    changing the working directory: that is the whole process's, and builds run in threads.)"""
    cg = ca.CodeGenerator(c_file.name, {"with_header": False})  # what Function.generate does
    cg.add(fn)
    cg.generate(f"{c_file.parent}{os.sep}")


def compile_cached(fn: ca.Function, key: str, cache_dir: Path,
                   source: Callable[[ca.Function, Path], None] | None = None) -> Path | None:
    """Generate C for ``fn`` (``source`` writes it), compile it with gcc once per key and return
    the library; None (logged) when there is no C compiler. ``source`` defaults to ``fn`` alone as
    one C file. A file lock keeps parallel builders (tests, both arms' processes) from racing; the
    library appears atomically."""
    write = source or function_source
    return _compile_once(fn.name(), key, cache_dir, lambda folder, lib: _build(fn, folder, lib, write))


def compile_c_file(c_file: Path, cache_dir: Path) -> Path | None:
    """A C file of ours, compiled as the generated ones are, once per content."""
    text = c_file.read_text()
    key = f"{c_file.stem}-{hashlib.sha256(text.encode()).hexdigest()[:16]}"
    return _compile_once(c_file.stem, key, cache_dir,
                         lambda folder, lib: _build(None, folder, lib, lambda _fn, src: _write(src, text)))


def _write(path: Path, text: str) -> None:
    path.write_text(text)


def _compile_once(label: str, key: str, cache_dir: Path, build: Callable[[Path, Path], None]) -> Path | None:
    lib = library_path(cache_dir, key)
    folder = lib.parent
    if not lib.exists():
        if compiler() is None:
            log.warning("no C compiler (gcc/cc) on PATH: %s runs uncompiled (slower)", label)
            return None
        folder.mkdir(parents=True, exist_ok=True)
        with open(folder / ".lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not lib.exists():
                build(folder, lib)
    return lib


def _check_signature(so: ctypes.CDLL, fn: ca.Function, lib: Path) -> None:
    """Refuse a library whose entry point takes or gives other shapes than ``fn``: the call
    would read and write past the buffers (a stale library under a reused cache key)."""
    name = fn.name()
    n_in, n_out = getattr(so, f"{name}_n_in"), getattr(so, f"{name}_n_out")
    n_in.restype = n_out.restype = ctypes.c_longlong
    if (n_in(), n_out()) != (fn.n_in(), fn.n_out()):
        raise BuildError(f"{lib}: {name} has {n_in()} inputs and {n_out()} outputs, "
                         f"not {fn.n_in()} and {fn.n_out()}")
    for kind, expected in (("in", fn.sparsity_in), ("out", fn.sparsity_out)):
        sparsity = getattr(so, f"{name}_sparsity_{kind}")
        sparsity.restype = ctypes.POINTER(ctypes.c_longlong)
        sparsity.argtypes = [ctypes.c_longlong]
        for i in range(fn.n_in() if kind == "in" else fn.n_out()):
            # casadi's compact form: [rows, cols, 1] when dense, else [rows, cols, column offsets
            # (the first 0)..., row indices...]
            sp = sparsity(i)
            rows, cols = sp[0], sp[1]
            nnz = rows * cols if sp[2] == 1 else sp[2 + cols]
            want = expected(i)
            if (rows, cols, nnz) != (want.size1(), want.size2(), want.nnz()):
                raise BuildError(f"{lib}: {name} {kind}put {i} is {rows}x{cols} (nnz {nnz}), "
                                 f"not {want.size1()}x{want.size2()} (nnz {want.nnz()})")


class CFunction:
    """A generated, compiled CasADi function called through ctypes on preallocated numpy buffers.

    Through ``ca.external`` each call converts every input and output between numpy and DM
    (~10 µs an output: more than a small kinematics function computes). Here the generated
    entry point reads and writes numpy memory directly. Dense inputs and outputs only
    (``ca.densify`` them when building). Inputs not passed keep what was last written (at first
    the function's defaults). Calls are serialised by a lock; results are copies. A generated
    solver keeps state in the library's static memory: get it with :meth:`load` (one per library
    and process). A plain function has none, so a caller may own an instance and call
    :meth:`evaluate` on its buffers.
    """

    def __init__(self, fn: ca.Function, lib: Path) -> None:
        name = fn.name()
        for kind, n in (("in", fn.n_in()), ("out", fn.n_out())):
            for i in range(n):
                sp = fn.sparsity_in(i) if kind == "in" else fn.sparsity_out(i)
                if not sp.is_dense():
                    raise ValueError(f"{name}: {kind}put {i} is not dense (ca.densify it)")
        try:
            self._lib = ctypes.CDLL(str(lib))
            self._eval = getattr(self._lib, name)
            work = getattr(self._lib, f"{name}_work")
        except (OSError, AttributeError) as exc:
            raise BuildError(f"cannot load {name} from {lib}: {exc}") from exc
        _check_signature(self._lib, fn, lib)
        sizes = [ctypes.c_longlong() for _ in range(4)]  # casadi_int: long long in generated code
        if work(*map(ctypes.byref, sizes)) != 0:
            raise BuildError(f"{name}_work failed")
        # Generated solvers keep their state in static memory slots (one, by default) of the
        # library, which is loaded once per path and process: hence one CFunction per library
        # (:meth:`load`), holding its slot.
        getattr(self._lib, f"{name}_incref")()
        mem = getattr(self._lib, f"{name}_checkout")()
        if mem < 0:
            raise BuildError(f"{name}: no free memory slot in {lib}")
        sz_arg, sz_res, sz_iw, sz_w = (max(1, v.value) for v in sizes)
        self._ins = [np.full((fn.size1_in(i), fn.size2_in(i)), fn.default_in(i), order="F") for i in range(fn.n_in())]
        self._outs = [np.zeros((fn.size1_out(i), fn.size2_out(i)), order="F") for i in range(fn.n_out())]
        self._flat_ins = [b.reshape(-1, order="F") for b in self._ins]  # views of the same memory
        self._iw = np.zeros(sz_iw, dtype=np.int64)
        self._w = np.zeros(sz_w)
        ptrs = ctypes.c_void_p * max(sz_arg, sz_res)
        self._arg = ptrs(*[a.ctypes.data for a in self._ins])
        self._res = ptrs(*[a.ctypes.data for a in self._outs])
        self._eval.restype = ctypes.c_int
        self._eval.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        self._call_args = (self._arg, self._res, self._iw.ctypes.data, self._w.ctypes.data, mem)
        self._name = name
        self._lock = threading.Lock()

    @classmethod
    def load(cls, fn: ca.Function, lib: Path) -> CFunction:
        """The process's one CFunction for ``fn`` in ``lib``."""
        key = (str(Path(lib).resolve()), fn.name())
        with _LOADED_LOCK:
            if key not in _LOADED:
                _LOADED[key] = cls(fn, lib)
            return _LOADED[key]

    def __call__(self, *inputs: np.ndarray | float) -> list[np.ndarray]:
        if len(inputs) > len(self._ins):
            raise TypeError(f"{self._name} takes {len(self._ins)} inputs, got {len(inputs)}")
        with self._lock:
            for buf, flat, x in zip(self._ins, self._flat_ins, inputs):  # noqa: B905 (the rest keep theirs)
                if isinstance(x, np.ndarray) and x.shape == flat.shape:
                    flat[:] = x  # a vector: straight into the column-major buffer
                else:
                    buf[...] = np.reshape(x, buf.shape, order="F")
            if self._eval(*self._call_args) != 0:
                raise RuntimeError(f"{self._name} failed")
            return [o.copy() for o in self._outs]

    @property
    def inputs(self) -> list[np.ndarray]:
        """The input buffers themselves, flat (column-major order), for :meth:`evaluate`."""
        return self._flat_ins

    @property
    def outputs(self) -> list[np.ndarray]:
        """The output buffers themselves (valid until the next call)."""
        return self._outs

    def evaluate(self) -> None:
        """One call on the buffers as they are, no lock and no copies: for a caller that owns this
        instance (not one from :meth:`load`) and sets only the inputs that change, e.g. an
        optimiser's x at every evaluation and its parameters once per solve."""
        if self._eval(*self._call_args) != 0:
            raise RuntimeError(f"{self._name} failed")


_LOADED: dict[tuple[str, str], CFunction] = {}
_LOADED_LOCK = threading.Lock()


def compiler() -> str | None:
    return shutil.which("gcc") or shutil.which("cc")


def _build(fn: ca.Function | None, folder: Path, lib: Path,
           source: Callable[[Any, Path], None]) -> None:
    cc = compiler()
    if cc is None:
        raise BuildError("no C compiler (gcc/cc) on PATH")
    t0 = time.monotonic()
    # This builder's own file names: a build killed with its process leaves them behind, and
    # the next builder must not write over another's.
    src, tmp = folder / f"solver_{os.getpid()}.c", folder / f"solver_{os.getpid()}.so"  # (C names)
    source(fn, src)
    # The compiler runs in a session of its own under a shell that watches this process: if it
    # dies (killed, or exits mid-build), the shell kills the whole session, gcc's cc1 and as
    # included, so a build never outlives the process that wanted it (a benchmark would otherwise
    # time rows against a compiler still running). The library lands last, by an atomic rename
    # after the source is removed: a reader never sees a half-written one.
    script = (f'"$0" {" ".join(CFLAGS)} -shared -o "$1" "$2" -lm & cc=$!; '
              'while kill -0 $cc 2>/dev/null; do kill -0 "$4" 2>/dev/null || kill -KILL 0; sleep 0.1; done; '
              'wait $cc; rc=$?; rm -f "$2"; '
              'if [ $rc -eq 0 ]; then mv -f "$1" "$3"; else rm -f "$1"; exit $rc; fi')
    proc = run_at_normal_priority(["sh", "-c", script, cc, str(tmp), str(src), str(lib), str(os.getpid())],
                                  capture_output=True, text=True, check=False, start_new_session=True)
    if proc.returncode != 0:
        raise BuildError(f"gcc failed on {src}: {proc.stderr[-2000:]}")
    log.info("compiled %s in %.1f s", lib, time.monotonic() - t0)
