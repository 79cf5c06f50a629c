"""The on-disk cache of CasADi Functions (tdscr_ctrl/function_cache.py) and of compiled objects by recipe
(ik/compiled.compile_cached): what comes from the cache is what would have been built; a changed recipe
misses; a damaged file is rebuilt without an error."""

from __future__ import annotations

import shutil
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from tdscr_ctrl import function_cache
from tdscr_ctrl.ik import compiled
from tdscr_ctrl.model.catheter import FUNCTIONS, CatheterModel


@pytest.fixture
def cache(monkeypatch, tmp_path):
    monkeypatch.setenv("TDSCR_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("TDSCR_FUNCTION_CACHE", raising=False)
    return tmp_path / "cache"


def _probe(scale: float = 2.0) -> ca.Function:
    x, p = ca.SX.sym("x", 3), ca.SX.sym("p", 2)
    return ca.Function("probe", [x, p], [ca.sin(x) * p[0] + scale * x**2 * p[1], ca.sumsqr(x)], ["x", "p"], ["y", "n"])


def test_a_saved_function_loads_with_the_same_outputs(cache):
    f = _probe()
    key = function_cache.key_of("probe", "recipe 1")
    assert function_cache.load("probe", key) is None  # nothing cached yet
    function_cache.save(f, key)
    g = function_cache.load("probe", key)
    assert g is not None and g.name() == "probe" and g.name_out() == ["y", "n"]
    rng = np.random.default_rng(3)
    for _ in range(5):
        args = [rng.normal(size=3), rng.normal(size=2)]
        for a, b in zip(f.call(args), g.call(args)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_another_recipe_misses_and_the_cache_can_be_turned_off(cache, monkeypatch):
    key = function_cache.key_of("probe", "recipe 1")
    function_cache.save(_probe(), key)
    assert function_cache.key_of("probe", "recipe 2") != key
    assert function_cache.load("probe", function_cache.key_of("probe", "recipe 2")) is None
    monkeypatch.setenv("TDSCR_FUNCTION_CACHE", "0")
    assert function_cache.load("probe", key) is None
    built = []
    function_cache.cached("probe", key, lambda: built.append(1) or _probe())
    assert built == [1]


@pytest.mark.parametrize("damage", ["truncated", "garbage", "payload changed", "empty"])
def test_a_damaged_file_is_rebuilt_without_an_error(cache, damage):
    key = function_cache.key_of("probe", "recipe 1")
    function_cache.save(_probe(), key)
    path = function_cache.path_for("probe", key)
    data = path.read_bytes()
    bad = {"truncated": data[: len(data) // 2], "garbage": b"\x00\xff" * 500, "empty": b"",
           "payload changed": data[:-40] + bytes([data[-40] ^ 1]) + data[-39:]}[damage]
    path.write_bytes(bad)
    assert function_cache.load("probe", key) is None
    assert not path.exists()  # removed: the next save writes it whole
    built = []
    f = function_cache.cached("probe", key, lambda: built.append(1) or _probe())
    assert built == [1] and f.name() == "probe" and path.exists()
    assert function_cache.load("probe", key) is not None


def test_a_function_of_another_name_in_the_file_is_not_used(cache):
    key = function_cache.key_of("x")
    function_cache.save(_probe(), key)
    function_cache.path_for("probe", key).rename(function_cache.path_for("other", key))
    assert function_cache.load("other", key) is None


def test_pruning_removes_the_least_recently_used_files(cache):
    import os

    for i in range(3):
        function_cache.save(_probe(float(i + 1)), function_cache.key_of("probe", str(i)))
    paths = [function_cache.path_for("probe", function_cache.key_of("probe", str(i))) for i in range(3)]
    for age, path in zip((300, 200, 100), paths):
        os.utime(path, (path.stat().st_atime - age, path.stat().st_mtime - age))
    function_cache.prune(max_bytes=paths[1].stat().st_size + paths[2].stat().st_size)
    assert [p.exists() for p in paths] == [False, True, True]


def test_the_model_loads_its_functions_from_the_cache_with_the_same_numbers(cache, paper_desc):
    fresh = CatheterModel(paper_desc)
    names = ("fk", "chain")
    built = {n: fresh.function(n) for n in names}  # built (all at once), these three saved
    files = sorted(p.name for p in (cache / "functions").iterdir())
    assert files == sorted(f"{n}_{fresh.cache_key}.casadi" for n in names)
    again = CatheterModel(paper_desc)
    rng = np.random.default_rng(7)
    for n in names:
        g = again.function(n)
        assert g is not built[n] and n not in again._unsaved
        for _ in range(3):
            s = np.where(rng.uniform(size=2) < 0.5, -1.0, 1.0)
            x = rng.uniform(-3e-3, 3e-3, size=2) if n == "fk" else rng.uniform(-0.05, 0.05, size=2)
            for a, b in zip(built[n].call([x, s, fresh.p_nominal]), g.call([x, s, again.p_nominal])):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=n)
    assert len(again._functions) == len(names)  # nothing else was built or loaded
    assert set(FUNCTIONS) >= set(names)
    with pytest.raises(KeyError, match="no Function"):
        again.function("nope")


def test_a_changed_description_has_another_key(cache, paper_desc):
    seg = replace(paper_desc.segments[0], mu=paper_desc.segments[0].mu + 0.01)
    other = replace(paper_desc, segments=(seg, *paper_desc.segments[1:]))
    a, b = CatheterModel(paper_desc), CatheterModel(other)
    assert a.cache_key != b.cache_key
    assert CatheterModel(paper_desc, "simplified").cache_key != a.cache_key
    renamed = replace(paper_desc, name="another name", source="elsewhere.toml")
    assert CatheterModel(renamed).cache_key == a.cache_key  # name and provenance do not change the model


@pytest.mark.skipif(not shutil.which(compiled.CC), reason=f"no C compiler ({compiled.CC})")
def test_a_compiled_object_is_found_by_its_recipe_without_building(cache, monkeypatch):
    monkeypatch.delenv("TDSCR_NO_COMPILE", raising=False)
    key = function_cache.key_of("probe recipe")
    first = compiled.compile_cached(_probe, name="probe", key=key, purpose="a test function")
    assert first.backend == "c"
    calls = []

    def build():
        calls.append(1)
        return _probe()

    again = compiled.compile_cached(build, name="probe", key=key)
    assert again.backend == "c" and calls == []  # loaded by its recipe: nothing built
    assert again.out_names == ("y", "n") and again.in_sizes == [3, 2] and again.out_sizes == [3, 1]
    x, p = np.array([0.3, -1.2, 2.0]), np.array([0.7, -0.4])
    for a, b in zip(first(x, p), again(x, p)):
        np.testing.assert_array_equal(a, b)
    assert again.function.name() == "probe" and calls == [1]  # the Function itself: built when asked for
    key2 = function_cache.key_of("probe recipe 2")  # (a library already loaded stays loaded: another key)
    (cache / f"probe_r{key2}.so").write_bytes(b"not a shared object")
    third = compiled.compile_cached(build, name="probe", key=key2)  # damaged: rebuilt, no error
    assert third.backend == "c" and calls == [1, 1]
    np.testing.assert_array_equal(third(x, p)[0], first(x, p)[0])
