"""Workspace and dexterity: ranges, symmetry, and an independent brute-force check at one offset."""

from __future__ import annotations

import numpy as np
import pytest

from tdscr_ctrl.conventions import initial_direction, wrap_deg
from tdscr_ctrl.errors import InputError
from tdscr_ctrl.workspace import compute_workspace, intervals_deg, write_csv

STEP = 2.0  # deg: coarse, for speed; the command uses 0.5


@pytest.fixture(scope="module")
def ws(paper_model):
    return compute_workspace(paper_model, heading_step_deg=STEP, samples=31, compiled=False)


def test_dexterity_is_a_fraction_and_range_matches_cells(ws):
    assert np.all((ws.dexterity >= 0) & (ws.dexterity <= 1))
    np.testing.assert_allclose(ws.range_deg, ws.reach.sum(axis=1) * STEP)
    assert ws.dexterity.max() > 0.5 and ws.range_deg[0] == 0 and ws.range_deg[-1] == 0  # bins cover the reach


def test_symmetric_under_rotation(ws):
    """Rotating by 180 deg maps (x, phi) to (-x, -phi): the set at -x is the negated set at x."""
    n = ws.cell_deg.size
    neg = (n - np.arange(n)) % n  # cell of -phi
    for i in range(ws.offsets_mm.size):
        j = ws.offsets_mm.size - 1 - i
        assert ws.offsets_mm[j] == pytest.approx(-ws.offsets_mm[i])
        np.testing.assert_array_equal(ws.reach[j], ws.reach[i][neg])


def test_without_rotation_the_model_is_mirror_symmetric_up_to_the_axis_offset(ws, paper_desc):
    """q -> -q mirrors the backbone; the spring axis lies D0/2 off it (tests/test_model.py), so a mirrored
    shape of heading phi has x' = -x + D0 (cos phi - 1): x_min(-phi) + x_max(phi) = D0 (cos phi - 1)."""
    np.testing.assert_allclose(ws.heading_deg[::-1], -ws.heading_deg)
    expect = paper_desc.D0_mm * (np.cos(np.radians(ws.heading_deg)) - 1.0)
    np.testing.assert_allclose(ws.x_min_mm[::-1] + ws.x_max_mm, expect, atol=1e-5)  # line sampling: 1e-6 mm


def test_brute_force_at_one_offset(paper_model, paper_desc, ws):
    """Independent evaluation at x0 = 30 mm: the displacement-control FK over dense lines theta_I + theta_II = phi
    (q = D0 theta, directions sign q) in q space, both rotations, headings folded on the circle."""
    x0, D0 = 30.0, paper_desc.D0_mm
    tmax = np.radians(paper_desc.bending_limit_deg)
    phis = np.arange(-300.0, 300.0 + 1e-9, 10.0)
    th1 = np.linspace(-tmax, tmax, 121)
    q_rows, owner = [], []
    for k, ph in enumerate(np.radians(phis)):
        t1 = th1[np.abs(ph - th1) <= tmax]
        q_rows.append(np.column_stack([t1, ph - t1]) * D0)
        owner.append(np.full(t1.size, k))
    q = np.vstack(q_rows)
    owner = np.concatenate(owner)
    x = paper_model.tip_pose(q, initial_direction(q))["x_mm"]
    reach_brute = set()
    for k, ph in enumerate(phis):
        xs = x[owner == k]
        if xs.min() <= x0 <= xs.max():
            reach_brute.add(round(float(wrap_deg(ph))))
        if xs.min() <= -x0 <= xs.max():  # rotated by 180 deg: heading -phi at +x0
            reach_brute.add(round(float(wrap_deg(-ph))))
    i = int(np.argmin(np.abs(ws.offsets_mm - x0)))
    assert ws.offsets_mm[i] == pytest.approx(x0)
    cells = {round(float(c)): bool(ws.reach[i, j]) for j, c in enumerate(ws.cell_deg)}
    disagree = [h for h in range(-180, 180, 10) if (h in reach_brute) != cells[h]]
    # the line sampling of the brute force (2.5 deg in theta_I) decides boundary headings only
    near_boundary = []
    for h in disagree:
        ok = [cells[round(float(wrap_deg(h + d)))] for d in (-4, -2, 2, 4)]
        near_boundary.append(any(ok) and not all(ok))
    assert all(near_boundary), disagree
    assert len(disagree) <= 2
    brute_range = 10.0 * len(reach_brute)
    assert ws.range_deg[i] == pytest.approx(brute_range, abs=20.0)


def test_csv_and_intervals(ws, tmp_path):
    p = tmp_path / "ws.csv"
    write_csv(ws, p)
    lines = p.read_text().splitlines()
    assert lines[0] == "offset_mm,range_deg,dexterity,intervals_deg"
    assert len(lines) == ws.offsets_mm.size + 1
    i = int(np.argmin(np.abs(ws.offsets_mm)))
    total = 0.0
    for a, b in intervals_deg(ws, i):
        total += (b - a) % 360.0 or 360.0
    assert total == pytest.approx(ws.range_deg[i])


def test_bad_settings(paper_model):
    with pytest.raises(InputError):
        compute_workspace(paper_model, heading_step_deg=7.0, compiled=False)
