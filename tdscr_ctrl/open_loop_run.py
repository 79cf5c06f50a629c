"""Open loop on a simulated plant: a trajectory's inputs through the safety layer, no feedback.

The paper's open-loop rows of Table I (``tdscr poses``): each model variant's IK solution
sent from the straight catheter; the encoders, camera and the plant's truth are recorded.
"""

from __future__ import annotations

import math
import time

from .loop import LoopRun, NotRecorded, world_from_base
from .recording.sink import RunRecorder
from .signals import Setpoint, StepRecord


def open_loop(safe, plant, traj, rate_hz: float, name: str, logs_dir: str, desc, finish=None,
              record: bool = True) -> LoopRun:
    """Send ``traj``'s inputs through ``safe`` (a SafeActuator in front of ``plant``) at ``rate_hz``
    for its duration; record to ``logs_dir`` (``desc`` as the run's description). The returned run
    holds ``t_s``, ``phase``, ``truth_world`` and ``truth_rot_ins`` (the other arrays stay empty).
    ``finish(run) -> dict`` (a tdscr_ctrl.verdict task report) is written into the recording at the end;
    ``record=False`` writes nothing (``run.recording`` is "")."""
    dt = 1.0 / rate_hz
    n = int(math.floor(traj.duration_s / dt)) + 1
    run = LoopRun()
    wall = time.perf_counter()
    with (RunRecorder(name, logs_dir) if record else NotRecorded()) as rec:
        rec.log_static(desc, task={"kind": "pose_set", "open_loop": True, "name": name},
                       plant={"name": plant.name, "seed": plant.seed})
        t0 = plant.t_s
        for k in range(n):
            t = k * dt
            _, u = traj.sample([t])
            enc = safe.read()
            samples = plant.camera.poll(t0 + t)
            safe.send(Setpoint.from_array(u[0]))
            rep = safe.last_report
            tb = plant.truth_pose()
            drive = plant.drive_positions()
            run.t_s.append(t)
            run.phase.append(traj.phase_at(t))
            run.truth_world.append(world_from_base(tb, drive[3]))
            run.truth_rot_ins.append((drive[2], drive[3]))
            rec.log_step(StepRecord(step=k, t_s=t, encoder=enc, sent=rep.sent, requested=rep.requested,
                                    safety_clipped=rep.clipped, safety_refused=rep.refused, camera=tuple(samples),
                                    truth=tb, tension_N=plant.truth_tension_N()))
            safe.wait_until(t0 + t + dt)
        run.recording = str(rec.path)
        if finish is not None:
            report = finish(run)
            if report is not None and record:
                rec.log_report(report)
    run.wall_s = time.perf_counter() - wall
    return run.freeze()
