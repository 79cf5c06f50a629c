"""CasADi Functions compiled to C with the machine's C compiler, called through ctypes.

The IK loop and the workspace sweep call one Function many times with small inputs.
The CasADi virtual machine costs ~60 us per chain evaluation plus ~14 us of Python
call overhead; generated C compiled with ``gcc -O2`` evaluates the same graph in ~9 us
and a ctypes call into it costs ~1 us. :func:`compile_function` generates the C code of
a Function, compiles it once into a shared object cached under :func:`cache_dir`
(keyed by a hash of the source, the compiler and its flags) and returns a callable
with the Function's signature. When no compiler works, it says so once on stderr and
falls back to the Function itself (same results, slower).

:func:`compile_cached` does the same for a Function that is expensive to *build* (the fast
IK loop: ~0.5 s of symbolic work before any C exists): it is given a builder and a recipe
key (:func:`tdscr_ctrl.function_cache.key_of`), and a later process loads the compiled object
of that key without building anything; the Function itself is built only if it is needed
(the CasADi fallback, :attr:`CompiledFunction.function`).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from operator import itemgetter
from pathlib import Path

import casadi as ca
import numpy as np

from .. import function_cache
from ..function_cache import cache_dir

#: Compiler command and flags. -O2: -O3/-march=native gain < 10 % here and make the cache machine-specific.
CC = os.environ.get("CC", "gcc")
CFLAGS = ("-O2", "-fPIC", "-shared")
#: optimisation levels a Function may be compiled at (``optimise=``): -O1 for the largest graphs
#: (the model's unrolled ``fk``: ~20 s of gcc at -O1, minutes at -O2, the code as fast within ~10 %)
OPTIMISE = ("-O1", "-O2")
_CC_VERSION: str | None = None
_WARNED: set[str] = set()


def _compiler_version() -> str:
    global _CC_VERSION
    if _CC_VERSION is None:
        try:
            out = subprocess.run([CC, "--version"], capture_output=True, text=True, timeout=30)
            _CC_VERSION = out.stdout.splitlines()[0] if out.returncode == 0 and out.stdout else ""
        except (OSError, subprocess.SubprocessError):
            _CC_VERSION = ""
    return _CC_VERSION


def _say(key: str, message: str) -> None:
    if key not in _WARNED:
        _WARNED.add(key)
        print(f"tdscr_ctrl: {message}", file=sys.stderr)


class CompiledFunction:
    """A Function evaluated by its compiled C code (``backend == "c"``) or by CasADi (``"casadi"``).

    Call with one array per Function input (dense, column-major like CasADi); returns a
    tuple of 1-D float arrays (the outputs' nonzeros, column-major). Output buffers are
    reused between calls: copy what you keep.
    """

    def __init__(self, f: ca.Function | None, library: Path | None, build=None):
        self._function, self._build = f, build
        self._vm_shapes = None  # (input shapes, outputs dense) of the CasADi VM path, read on its first call
        self.backend = "casadi"
        self.library = library
        lib = None
        if f is None:  # a cached library, its signature read from it (the Function is built only if needed)
            lib = ctypes.CDLL(str(library))
            self.name = build.function_name
            sig = _library_signature(lib, self.name)
        else:
            self.name = f.name()
            sig = ([f.nnz_in(i) for i in range(f.n_in())], tuple(f.name_out()),
                   [f.nnz_out(i) for i in range(f.n_out())], [f.sparsity_in(i).is_dense() for i in range(f.n_in())])
        self.in_sizes, self.out_names, self.out_sizes, dense = sig  # out_names read once (microseconds a call)
        self.n_in, self.n_out = len(self.in_sizes), len(self.out_sizes)
        for i in range(self.n_in):
            if not dense[i]:
                raise ValueError(f"{self.name}: input {i} must be dense")
        if library is not None:
            self._load(library, lib)

    @property
    def function(self) -> ca.Function:
        """The CasADi Function (built now if the compiled object came from the cache)."""
        if self._function is None:
            self._function = self._build()
        return self._function

    def _load(self, library: Path, lib=None) -> None:
        lib = lib or ctypes.CDLL(str(library))
        fn = getattr(lib, self.name)
        work = getattr(lib, f"{self.name}_work")
        ci = ctypes.c_longlong
        sz = [ci(0) for _ in range(4)]
        work(*(ctypes.byref(s) for s in sz))
        n_arg, n_res, n_iw, n_w = (int(s.value) for s in sz)
        self._in_bufs = [np.zeros(n) for n in self.in_sizes]
        self._out_bufs = [np.zeros(n) for n in self.out_sizes]
        dp = ctypes.POINTER(ctypes.c_double)
        self._arg = (dp * max(n_arg, 1))(*[b.ctypes.data_as(dp) for b in self._in_bufs])
        self._res = (dp * max(n_res, 1))(*[b.ctypes.data_as(dp) for b in self._out_bufs])
        self._iw = (ci * max(n_iw, 1))()
        self._w = (ctypes.c_double * max(n_w, 1))()
        getattr(lib, f"{self.name}_incref")()
        checkout = getattr(lib, f"{self.name}_checkout", None)
        self._mem = int(checkout()) if checkout is not None else 0
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        self._fn, self._lib = fn, lib
        self._ptrs = (ctypes.addressof(self._arg), ctypes.addressof(self._res),
                      ctypes.addressof(self._iw), ctypes.addressof(self._w))
        self.backend = "c"

    def call_vector(self, u: np.ndarray) -> np.ndarray:
        """Fast path for a Function of one dense vector input and one output: returns the output buffer."""
        if self.backend == "c":
            self._in_bufs[0][:] = u
            a, r, iw, w = self._ptrs
            if self._fn(a, r, iw, w, self._mem) != 0:
                raise FloatingPointError(f"compiled function {self.name} reported an evaluation error")
            return self._out_bufs[0]
        return np.asarray(self.function(u), dtype=float).ravel(order="F")

    def named(self, *inputs) -> dict[str, np.ndarray]:
        """As a call, the outputs by the Function's output names (buffers reused: copy what you keep)."""
        return dict(zip(self.out_names, self(*inputs)))

    def outputs(self, *names: str):
        """A call returning the outputs ``names``, in that order, as a tuple: the names are resolved
        to positions here, once, so that each call costs what a positional call costs."""
        missing = [n for n in names if n not in self.out_names]
        if missing or not names:
            raise KeyError(f"{self.name} has no output {', '.join(missing) or '(none asked)'}; "
                           f"its outputs: {', '.join(self.out_names)}")
        pick = itemgetter(*(self.out_names.index(n) for n in names))
        if len(names) == 1:
            return lambda *inputs: (pick(self(*inputs)),)
        return lambda *inputs: pick(self(*inputs))

    def __call__(self, *inputs) -> tuple[np.ndarray, ...]:
        if self.backend == "c":
            for buf, x in zip(self._in_bufs, inputs):
                buf[:] = np.ravel(x, order="F")
            a, r, iw, w = self._ptrs
            if self._fn(a, r, iw, w, self._mem) != 0:
                raise FloatingPointError(f"compiled function {self.name} reported an evaluation error")
            return tuple(self._out_bufs)
        return self._vm(inputs)

    def _vm(self, inputs) -> tuple[np.ndarray, ...]:
        """The CasADi VM's answer in the same form (shapes of the Function read once)."""
        if self._vm_shapes is None:
            f = self.function
            self._vm_shapes = ([None if f.size2_in(i) == 1 else (f.size1_in(i), f.size2_in(i)) for i in range(self.n_in)],
                               [f.sparsity_out(i).is_dense() for i in range(self.n_out)])
        shapes, dense = self._vm_shapes
        out = self.function.call([x if sh is None else np.reshape(np.asarray(x, float), sh, order="F")
                                  for x, sh in zip(inputs, shapes)])
        return tuple(np.array(o.nonzeros(), dtype=float) if d else np.asarray(o, dtype=float).ravel(order="F")
                     for o, d in zip(out, dense))


def _library_signature(lib, name: str):
    """(input sizes, output names, output sizes, inputs dense) of the generated C of Function ``name``."""
    ci = ctypes.c_longlong
    for sym, res in (("n_in", ci), ("n_out", ci), ("name_in", ctypes.c_char_p), ("name_out", ctypes.c_char_p),
                     ("sparsity_in", ctypes.POINTER(ci)), ("sparsity_out", ctypes.POINTER(ci))):
        g = getattr(lib, f"{name}_{sym}")
        g.restype = res
        if sym.startswith(("name", "sparsity")):
            g.argtypes = [ci]

    def nnz_dense(sp):  # CasADi's compressed pattern: nrow, ncol, then 1 (dense) or colind[ncol + 1], row[nnz]
        nrow, ncol = sp[0], sp[1]
        if sp[2] == 1:  # (a column index list starts with 0)
            return nrow * ncol, True
        nnz = sp[2 + ncol]
        return nnz, nnz == nrow * ncol

    f = lambda sym: getattr(lib, f"{name}_{sym}")  # noqa: E731
    ins = [nnz_dense(f("sparsity_in")(i)) for i in range(f("n_in")())]
    outs = [nnz_dense(f("sparsity_out")(i)) for i in range(f("n_out")())]
    names = tuple(f("name_out")(i).decode() for i in range(f("n_out")()))
    return [n for n, _ in ins], names, [n for n, _ in outs], [d for _, d in ins]


def _serialised(f: ca.Function) -> str:
    """``f.serialize()`` (the same text in every process for the same graph); a Function that cannot be
    serialised is keyed on its generated C."""
    try:
        return f.serialize()
    except RuntimeError:
        with tempfile.TemporaryDirectory(prefix="tdscr_cg_") as tmp:
            return _generate_c(f, tmp).read_text()


def _generate_c(f: ca.Function, folder: str) -> Path:
    """``f``'s C source in ``folder`` (its path)."""
    cg = ca.CodeGenerator(f"{f.name()}.c", {"with_header": False})
    cg.add(f)
    cg.generate(folder + os.sep)
    return Path(folder, f"{f.name()}.c")


def compile_function(f: ca.Function, *, purpose: str = "", enabled: bool = True, optimise: str = "-O2") -> CompiledFunction:
    """Compile ``f`` to C (cached) and return a callable; fall back to CasADi if that is impossible.

    ``purpose`` names the job in the one-line messages (first compilation, fallback).
    ``enabled=False`` (or the environment variable TDSCR_NO_COMPILE) returns the
    CasADi-evaluated version directly. ``optimise``: gcc's level, one of :data:`OPTIMISE`
    (without -ffast-math either evaluates the graph's operations as CasADi's VM does).
    """
    if optimise not in OPTIMISE:
        raise ValueError(f"optimise must be one of {', '.join(OPTIMISE)}, got {optimise!r}")
    flags = (optimise, *CFLAGS[1:])
    if not enabled or os.environ.get("TDSCR_NO_COMPILE"):
        return CompiledFunction(f, None)
    version = _compiler_version()
    if not version:
        _say("nocc", f"no working C compiler ({CC}): compiled functions (fast IK, workspace sweep) run in the "
                     "CasADi VM instead (same results, slower)")
        return CompiledFunction(f, None)
    # the cache key: the Function's serialised form (its whole expression graph; about half the cost
    # of generating its C, which is done only when the library is not cached yet)
    key = hashlib.sha256("\0".join([_serialised(f), version, " ".join(flags), platform.machine(),
                                    ca.__version__]).encode()).hexdigest()[:16]
    target = cache_dir() / f"{f.name()}_{key}.so"
    with tempfile.TemporaryDirectory(prefix="tdscr_cg_") as tmp:
        if not target.exists():
            src = _generate_c(f, tmp)
            _say(f"cc:{f.name()}", f"compiling {purpose or f.name()} with {CC} (once; cached in {cache_dir()}) ...")
            try:
                target.parent.mkdir(parents=True, exist_ok=True)
                obj = Path(tmp, f"{f.name()}.so")
                res = subprocess.run([CC, *flags, "-o", str(obj), str(src), "-lm"],
                                     capture_output=True, text=True, timeout=900)
                if res.returncode != 0:
                    raise OSError(res.stderr.strip().splitlines()[-1] if res.stderr.strip() else "compiler failed")
                part = target.with_suffix(f".{os.getpid()}.part")
                shutil.copyfile(obj, part)
                os.replace(part, target)  # atomic: a concurrent process sees all or nothing
            except (OSError, subprocess.SubprocessError) as exc:
                _say(f"ccfail:{f.name()}", f"cannot compile {purpose or f.name()} ({exc}); using the CasADi VM (slower)")
                return CompiledFunction(f, None)
    try:
        return CompiledFunction(f, target)
    except (OSError, AttributeError) as exc:
        _say(f"load:{f.name()}", f"cannot load {target} ({exc}); using the CasADi VM (slower)")
        return CompiledFunction(f, None)


def compile_cached(build, *, name: str, key: str, purpose: str = "", enabled: bool = True, optimise: str = "-O2",
                   vm_without_cache: bool = False) -> CompiledFunction:
    """:func:`compile_function` of ``build()`` (a Function named ``name``), cached under a recipe ``key``
    (:func:`tdscr_ctrl.function_cache.key_of` of what ``build`` makes it from): when an object of
    that key is cached it is loaded and nothing is built; else the Function is built, compiled
    (or found by its content) and filed under the key too. A file that does not load is rebuilt.
    With ``TDSCR_FUNCTION_CACHE=0`` the Function is always built (its object found by content;
    ``vm_without_cache``: evaluated in the CasADi VM instead, for a Function whose serialised
    form, the content key, costs more than the VM's evaluations it saves)."""
    if not function_cache.enabled() and vm_without_cache:
        return CompiledFunction(build(), None)
    if not (enabled and function_cache.enabled()) or os.environ.get("TDSCR_NO_COMPILE") or not _compiler_version():
        return compile_function(build(), purpose=purpose, enabled=enabled,  # (TDSCR_FUNCTION_CACHE=0: by content)
                                optimise=optimise)
    link = cache_dir() / f"{name}_r{key}{'' if optimise == '-O2' else optimise}.so"  # (the level: part of the recipe)
    if link.exists():
        try:
            return CompiledFunction(None, link, _named(build, name))
        except (OSError, AttributeError, ValueError):
            function_cache._remove(link)  # (a damaged file: rebuilt below)
    f = build()
    out = compile_function(f, purpose=purpose, enabled=enabled, optimise=optimise)
    if out.backend == "c" and out.library is not None:
        part = link.with_suffix(f".{os.getpid()}.part")
        try:
            try:
                os.link(out.library, part)  # the same file under its recipe's name (no copy)
            except OSError:
                shutil.copyfile(out.library, part)
            os.replace(part, link)
        except OSError:
            function_cache._remove(part)
    return out


def _named(build, name: str):
    """``build`` with the Function name it makes (how a cached library is read before anything is built)."""
    def make():
        f = build()
        if f.name() != name:
            raise ValueError(f"the builder of {name!r} made a Function named {f.name()!r}")
        return f
    make.function_name = name
    return make
