"""Measured-data files: format, units, NaN rows, time order, round trip."""

from __future__ import annotations

import numpy as np
import pytest

from tdscr_ctrl.data import MeasuredData, read_measured, write_measured
from tdscr_ctrl.errors import DataError

HEADER = "t_s,q1_mm,q2_mm,x_mm,y_mm,phi_deg\n"


def _write(tmp_path, text, name="d.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_round_trip_with_optional_columns(tmp_path):
    n = 5
    d = MeasuredData(
        np.arange(n) * 0.1, np.column_stack([np.linspace(0, 1, n), -np.linspace(0, 1, n)]),
        np.linspace(0, 10, n), np.full(n, 70.0), np.linspace(0, 40, n),
        rot_deg=np.zeros(n), ins_mm=np.ones(n), T_N=np.full((n, 2), 0.1),
    )
    back = read_measured(write_measured(tmp_path / "a.csv", d))
    np.testing.assert_allclose(back.q_mm, d.q_mm, atol=1e-6)
    np.testing.assert_allclose(back.pose(), d.pose(), atol=1e-6)
    np.testing.assert_allclose(back.T_N, d.T_N)
    assert back.skipped_rows == 0 and len(back) == n


def test_header_order_free_and_extra_columns_ignored(tmp_path):
    p = _write(tmp_path, "phi_deg,comment,t_s,x_mm,q2_mm,y_mm,q1_mm\n5,hello,0.0,1,0.2,70,0.1\n")
    d = read_measured(p)
    assert d.q_mm.tolist() == [[0.1, 0.2]] and d.phi_deg.tolist() == [5.0]


def test_nan_rows_are_skipped_and_counted(tmp_path):
    p = _write(tmp_path, HEADER + "0,0,0,0,72,0\n0.1,0.1,0,,,\n0.2,nan,0,1,71,1\n0.3,0.2,0,2,70,2\n")
    d = read_measured(p)
    assert len(d) == 2 and d.skipped_rows == 2
    kept = read_measured(p, keep_nan_pose=True)
    assert len(kept) == 3 and np.isnan(kept.x_mm[1])


@pytest.mark.parametrize(
    "text, match",
    [
        ("t_s,q1_m,q2_mm,x_mm,y_mm,phi_deg\n0,0,0,0,0,0\n", "wrong unit.*q1_mm"),
        ("t_s,q1_mm,q2_mm,x_mm,y_mm,phi_rad\n0,0,0,0,0,0\n", "wrong unit.*phi_deg"),
        ("t_s,q1_mm,x_mm,y_mm,phi_deg\n0,0,0,0,0\n", "missing column.*q2_mm"),
        (HEADER + "0,1200,0,0,72,0\n", "not mm of a catheter drive"),
        (HEADER + "0,0,0,0,72,0\n-1,0,0,0,72,0\n", "not in time order"),
        (HEADER + "0,abc,0,0,72,0\n", "line 2, column q1_mm: not a number"),
        (HEADER, "no usable rows"),
        ("", "empty file"),
    ],
)
def test_bad_files_give_clear_errors(tmp_path, text, match):
    with pytest.raises(DataError, match=match):
        read_measured(_write(tmp_path, text))


def test_missing_file(tmp_path):
    with pytest.raises(DataError, match="cannot read"):
        read_measured(tmp_path / "none.csv")
