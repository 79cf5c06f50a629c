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


def test_the_optimisation_level_is_part_of_the_key(compiling):
    x = ca.SX.sym("x", 2)
    f = ca.Function("probe_level", [x], [ca.sin(x) * x], ["x"], ["y"])
    c1 = compiled.compile_function(f, optimise="-O1")
    c2 = compiled.compile_function(f)
    assert c1.backend == c2.backend == "c" and c1.library != c2.library
    assert len(list(compiling.glob("probe_level_*.so"))) == 2
    np.testing.assert_array_equal(c1(np.array([0.3, -2.0]))[0], c2(np.array([0.3, -2.0]))[0])
    with pytest.raises(ValueError, match="optimise must be one of"):
        compiled.compile_function(f, optimise="-Ofast")


def test_vm_without_cache_builds_and_compiles_nothing(compiling, monkeypatch):
    monkeypatch.setenv("TDSCR_FUNCTION_CACHE", "0")
    x = ca.SX.sym("x")
    built = []

    def build():
        built.append(1)
        return ca.Function("probe_vm", [x], [3 * x], ["x"], ["y"])

    c = compiled.compile_cached(build, name="probe_vm", key="k", vm_without_cache=True)
    assert c.backend == "casadi" and built == [1] and not list(compiling.glob("probe_vm*"))
    assert float(c(np.array([2.0]))[0][0]) == 6.0


@pytest.mark.slow  # gcc -O1 of the model's fk: ~20 s
def test_the_planners_compiled_fk_is_tip_pose_bitwise(compiling, paper_model):
    from tdscr_ctrl.trajopt.tip import ModelTip

    tip = ModelTip(paper_model)
    assert tip.compiled
    rng = np.random.default_rng(3)
    q = rng.uniform(-3.0, 3.0, size=(40, 2))
    d = rng.choice([-1.0, 1.0], size=(40, 2))
    want, got = paper_model.tip_pose(q, d), tip.pose(q, d)
    assert set(got) == set(want)
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    one = tip.solve(q[0] / 1000.0, d[0], paper_model.p_nominal)
    f = paper_model.fk(q=q[0] / 1000.0, s=d[0], p=paper_model.p_nominal)
    for k, v in zip(("pose", "tension", "tau", "total_angle", "q_residual"), one):
        np.testing.assert_array_equal(v, np.asarray(f[k]).ravel(), err_msg=k)
