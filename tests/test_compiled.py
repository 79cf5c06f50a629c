"""The C-compiled path of CasADi Functions (ik/compiled.py): same numbers as the CasADi VM, cached on disk.

The rest of the suite runs with TDSCR_NO_COMPILE (tests/conftest.py: a cold compiler cache costs minutes of
gcc on a fresh machine); this file checks the compiled path itself on a small Function and on the
MPC linearisation of the paper's model, where the compiled and VM answers must agree.
"""

from __future__ import annotations

import shutil

import casadi as ca
import numpy as np
import pytest

from tdscr_ctrl.ik import compiled

pytestmark = pytest.mark.skipif(not shutil.which(compiled.CC), reason=f"no C compiler ({compiled.CC})")


@pytest.fixture
def compiling(monkeypatch, tmp_path):
    monkeypatch.delenv("TDSCR_NO_COMPILE", raising=False)
    monkeypatch.setenv("TDSCR_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_a_compiled_function_equals_the_vm_and_is_cached(compiling):
    x, p = ca.SX.sym("x", 3), ca.SX.sym("p", 2)
    f = ca.Function("probe", [x, p], [ca.sin(x) * p[0] + x**2 * p[1], ca.sumsqr(x)], ["x", "p"], ["y", "n"])
    c = compiled.compile_function(f, purpose="a test function")
    assert c.backend == "c"
    assert len(list(compiling.glob("probe_*.so"))) == 1
    rng = np.random.default_rng(0)
    for _ in range(5):
        xv, pv = rng.normal(size=3), rng.normal(size=2)
        y, n = c(xv, pv)
        np.testing.assert_allclose(y, np.asarray(f(xv, pv)[0]).ravel(), rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(n, float(f(xv, pv)[1]), rtol=1e-13)
    again = compiled.compile_function(f)  # from the cache: no second object
    assert again.backend == "c" and len(list(compiling.glob("probe_*.so"))) == 1


def test_no_compile_gives_the_vm(monkeypatch):
    monkeypatch.setenv("TDSCR_NO_COMPILE", "1")
    x = ca.SX.sym("x")
    assert compiled.compile_function(ca.Function("vm_only", [x], [2 * x])).backend != "c"


@pytest.mark.slow  # gcc -O2 of the linearisation: ~40 s
def test_the_compiled_mpc_linearisation_equals_the_vm(compiling, paper_model):
    from tdscr_ctrl.mpc import Linearizer

    f = Linearizer(paper_model, compile=False).at_tau  # the Function the MPC compiles
    c = compiled.compile_function(f, purpose="the MPC linearisation")
    assert c.backend == "c"
    rng = np.random.default_rng(1)
    for _ in range(3):
        args = [rng.uniform(-0.5, 0.5, size=2), np.array([1.0, -1.0]), paper_model.p_nominal]  # tau (rad), s, p
        for name, a, b in zip(f.name_out(), c(*args), f.call([ca.DM(v) for v in args])):
            np.testing.assert_allclose(a, np.asarray(b).ravel(order="F"), rtol=1e-10, atol=1e-12, err_msg=name)


@pytest.mark.parametrize("compile_", [True, False])
def test_outputs_by_name_are_the_positional_outputs(compiling, compile_):
    x, p = ca.SX.sym("x", 3), ca.SX.sym("p", 2)
    f = ca.Function("probe_named", [x, p], [ca.sin(x) * p[0], ca.sumsqr(x), x * p[1]], ["x", "p"], ["y", "n", "z"])
    c = compiled.compile_function(f, purpose="a test function", enabled=compile_)
    xv, pv = np.array([0.3, -1.2, 2.0]), np.array([0.7, -0.4])
    y, n, z = (o.copy() for o in c(xv, pv))
    z2, y2 = c.outputs("z", "y")(xv, pv)  # asked order, not the Function's
    np.testing.assert_array_equal(z2, z)
    np.testing.assert_array_equal(y2, y)
    (n2,) = c.outputs("n")(xv, pv)
    np.testing.assert_array_equal(n2, n)
    assert set(c.named(xv, pv)) == {"y", "n", "z"}
    with pytest.raises(KeyError, match="no output w; its outputs: y, n, z"):
        c.outputs("y", "w")
