"""What a real-time run prepares before its clock starts (rig/session.py). The reference
table (rig/reference_cache.py): its answers are the sampler's own, bitwise, for every step of
the path; a query off the table is sampled; every step of a run on a virtual clock, held
steps included, is answered from the table. The camera frames that arrived before the run
are not handed to its first step."""

from __future__ import annotations

import numpy as np
import pytest

from tdscr_ctrl.rig.reference_cache import PrecomputedReference, step_queries

from test_rig import short_plan  # noqa: F401  (the fixture: a short planned path)
from test_rig_realtime import SlowMPC, _VIRTUAL, device, follow_on, virtual_rig  # noqa: F401  (device: a fixture)


def _sampler_and_look(model, task, traj, rate_hz):
    from tdscr_ctrl.loop import MPC, mpc_settings_for, path_reference

    mpc = MPC(model, mpc_settings_for(task, compile=False), control_rate_hz=rate_hz)
    return path_reference(task, traj), mpc.horizon_s + mpc.settings.lead_s


def _bits(a) -> bytes:
    a = np.asarray(a)
    return a.dtype.str.encode() + str(a.shape).encode() + a.tobytes()


@pytest.mark.parametrize("rate_hz", [250.0, 500.0])
def test_the_table_answers_every_step_as_the_sampler_does_bitwise(paper_model, short_plan, rate_hz):
    task, traj = short_plan
    sample, look = _sampler_and_look(paper_model, task, traj, rate_hz)
    queries = step_queries(traj.duration_s, 1.0 / rate_hz, look)
    assert len(queries) == int(np.floor(traj.duration_s * rate_hz + 1e-9)) + 1
    table = PrecomputedReference(sample, traj.dirs_at, queries)
    assert len(table) == len(queries)  # (no two steps ask the same times)
    for q in queries:
        ref, u = table(q.copy())
        ref0, u0 = sample(q.copy())
        assert _bits(ref) == _bits(ref0) and _bits(u) == _bits(u0)
        assert _bits(table.dirs_at(q.copy())) == _bits(traj.dirs_at(q))
    assert table.hits == len(queries) and table.misses == 0
    # the reference's time as the loop forms it for step k after m held steps, (k - m) dt - 0.0, is on the table
    k, m, dt = 40, 7, 1.0 / rate_hz
    assert _bits(table.dirs_at(((k - m) * dt - 0.0) + 1.0 * look)) == _bits(traj.dirs_at(queries[k - m]))
    assert table.hits == len(queries) + 1


def test_a_query_off_the_table_is_sampled_and_answers_are_copies(paper_model, short_plan):
    task, traj = short_plan
    sample, look = _sampler_and_look(paper_model, task, traj, 250.0)
    queries = step_queries(1.0, 0.004, look)
    table = PrecomputedReference(sample, traj.dirs_at, queries)
    off = queries[10] + 1e-6  # a slowed reference: other times
    ref, u = table(off)
    ref0, u0 = sample(off)
    assert _bits(ref) == _bits(ref0) and _bits(u) == _bits(u0)
    assert _bits(table.dirs_at(off)) == _bits(traj.dirs_at(off))
    assert table.misses == 1 and table.hits == 0
    got, _ = table(queries[3])
    got[:] = np.nan  # the loop's copy, not the table's
    assert np.all(np.isfinite(table(queries[3])[0]))
    assert np.all(np.isfinite(table(list(queries[3]))[0]))  # (another type: sampled)


def test_every_step_of_a_held_real_time_run_takes_its_reference_from_the_table(paper_model, short_plan, tmp_path):
    """Slow steps on a virtual clock (miss streaks, held steps, a re-based schedule): the
    reference's time stays on the grid of the table, (k - held) dt, so no step samples it."""
    task, traj = short_plan
    rate = 100.0
    dt = 1.0 / rate
    slow = set(range(20, 32))

    def delay(k):
        if k in slow:
            _VIRTUAL["drv"].spend(1.5 * dt)
        elif k == 40:
            _VIRTUAL["drv"].spend(6.5 * dt)

    res = follow_on(paper_model, task, traj, tmp_path, virtual_rig(), rate, 0.6, lambda m: SlowMPC(m, delay),
                    supervise=False)
    timing, status = res.run.timing, list(res.run.status)
    held = np.cumsum([0] + [s.startswith("hold:deadline") for s in status[:-1]])
    assert held[-1] >= 2
    assert timing.reference_table == (timing.steps, 0)
    t_ref = np.asarray(res.run.t_ref_s)
    assert _bits(t_ref) == _bits(np.array([(k - int(m)) * dt - 0.0 for k, m in enumerate(held)]))
    assert any(line.startswith("reference over the horizon:") for line in timing.lines())


def test_the_frames_from_before_the_run_are_not_the_first_steps(paper_model, short_plan, tmp_path, device):
    """Through the socket device: the frames of the seconds between connecting and the clock's
    start are dropped (counted); the first step gets at most those of its own first period."""
    import tdscr_ctrl as td
    from tdscr_ctrl.recording.read import read_run

    task, traj = short_plan
    rig = tmp_path / "socket.toml"
    rig.write_text('driver = "tdscr_ctrl.rig.socket_driver:open_socket"\nrealtime = true\n'
                   f'[settings]\nport = {device.port}\nconnect_timeout_s = 10.0\n'
                   '[deadline]\nmiss_streak_hold = 1000\n')
    res = td.closed_loop(paper_model, traj, task=task, rig=str(rig), duration_s=0.5, logs=tmp_path,
                         control_rate_hz=50.0, compile=False)
    t = res.follow.run.timing
    assert t.camera_before_run >= 3  # (building the filter and the MPC after connecting takes > 0.1 s: 30 Hz frames)
    steps = np.asarray(read_run(res.follow.recording).camera_step)
    assert np.count_nonzero(steps == 0) < t.camera_before_run
