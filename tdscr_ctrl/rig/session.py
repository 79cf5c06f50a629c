"""One run on a rig: open the driver, time its backend, pace and record the loop, close it.

``loop.follow(..., rig=...)`` uses it; the loop body itself is loop.run_loop, the same for
simulated and wall-clock time (rig/monitor.py says how it is paced and accounted). A
real-time run is recorded by a writer process (:meth:`RigSession.recorder`,
rig/writer_process.py; a writer thread where the platform cannot fork, or for a recorder
made elsewhere: rig/writer.py).
"""

from __future__ import annotations

import gc
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from ..recording.sink import RunRecorder
from .config import RigConfig
from .idle import IdleGate
from .monitor import StepMonitor, TimedBackend
from .plugin import RigDriver, open_rig
from .priority import pin, raise_priority, restore, unpin
from .reference_cache import PrecomputedReference, step_queries
from .stalls import StallProbe
from .writer import ThreadedRecorder
from .writer_process import ProcessRecorder, fork_available

#: the interpreter's thread switch interval during a real-time run (default 5 ms): a writer
#: or receiver thread holding the GIL delays the control thread by at most about this much
SWITCH_INTERVAL_S = 2e-4
#: the writer process's SCHED_FIFO priority when the loop runs under real-time scheduling: after the loop and
#: the device, before the machine's other processes (at normal priority, or niceness -10, on a loaded machine
#: it fell behind and dropped steps)
WRITER_PRIORITY = 1


def preload(mpc) -> None:
    """Load before the clock starts what the controller would load on first use: the MPC's
    qpsolvers fallback (its import inside a step took ~35 ms and ~1400 page faults)."""
    s = getattr(mpc, "settings", None)
    if s is not None and (getattr(s, "fallback", False) or getattr(s, "backend", "") == "qpsolvers"):
        import qpsolvers  # noqa: F401


def precomputed_reference(kw: dict) -> PrecomputedReference:
    """The run's reference sampler (``kw``: run_loop's arguments) with its answers for every step of
    the run sampled now (rig/reference_cache.py), as the loop forms its queries: ``look`` = the
    MPC's horizon + its lead, the loop's period, the run's duration."""
    traj, mpc = kw["trajectory"], kw["mpc"]
    period_s = 1.0 / kw["settings"].control_rate_hz
    duration_s = traj.duration_s if kw.get("duration_s") is None else float(kw["duration_s"])
    look = mpc.horizon_s + mpc.settings.lead_s
    return PrecomputedReference(kw.get("reference") or traj.sample, traj.dirs_at,
                                step_queries(duration_s, period_s, look))


@dataclass(eq=False)
class RigSession:
    """An open rig with its step monitor (see the module docstring)."""

    config: RigConfig
    driver: RigDriver
    monitor: StepMonitor
    backend: TimedBackend
    reference: PrecomputedReference | None = None  # a real-time run's reference table (counts its hits)
    camera_before_run: int = 0  # a real-time run: camera frames that arrived before its clock started (dropped)

    @classmethod
    def open(cls, rig: RigConfig | str | Path, *, control_rate_hz: float, description, seed=None) -> "RigSession":
        cfg, drv = open_rig(rig, control_rate_hz=control_rate_hz, description=description, seed=seed)
        d = cfg.deadline
        mon = StepMonitor(1.0 / float(control_rate_hz), drv.actuator.now, realtime=cfg.realtime,
                          miss_streak_hold=d.miss_streak_hold, health=drv.health, alarms_source=drv.alarms,
                          fault_abort_s=d.fault_abort_s, late_start_hold_periods=d.late_start_hold_periods,
                          mpc_reserve_s=d.mpc_reserve_ms * 1e-3 if d.budget_mpc else None,
                          camera_idle_fraction=d.camera_idle_fraction if d.camera_after_send else 0.0)
        return cls(cfg, drv, mon, TimedBackend(drv.actuator, mon, host_clock=time.monotonic if cfg.realtime else None))

    # ---- what follow needs ------------------------------------------------------------------
    @property
    def camera(self):
        return self.driver.camera

    @property
    def sensors(self):
        return self.config.sensors or self.driver.sensors

    @property
    def truth(self):
        return self.driver.truth

    @property
    def safety(self):
        return self.config.safety

    @property
    def name(self) -> str:
        return self.driver.name or self.config.name

    @property
    def has_shape(self) -> bool:
        return self.truth is not None and getattr(self.truth, "has_shape", True)

    def recorder(self, task_name: str, logs_dir):
        """The run's recorder: a writer process on a real-time rig (started by :meth:`run`), else a RunRecorder."""
        if self.config.realtime and fork_available():
            # with real-time scheduling the writer is ahead of the machine's other processes too (below the loop's)
            d = self.config.deadline
            return ProcessRecorder(task_name, logs_dir, max_backlog_steps=d.record_queue_steps,
                                   realtime_priority=WRITER_PRIORITY if d.realtime_priority else 0,
                                   cpus=d.helper_cpus)

        return RunRecorder(task_name, logs_dir)

    def info(self) -> dict:
        return {"rig": self.config.to_dict(), "name": self.name, **self.driver.info}

    def run(self, run_loop, **kw):
        """``run_loop(**kw)`` with this rig's monitor; real time: the writer process started (a
        :meth:`recorder`), or another recorder behind a writer thread."""
        rec = kw.get("recorder")
        sink = None
        saved: dict = {}
        pinned: dict = {}
        frozen = False
        old = sys.getswitchinterval()
        try:
            if self.config.realtime:
                # the reference of every step sampled before the clock starts (the same values: a table;
                # before the gate: the driver's receiver keeps reading meanwhile)
                kw["reference"] = self.reference = precomputed_reference(kw)
                gate = IdleGate()  # the writer and the driver's receiver work while the loop sleeps (idle.py)
                gate.enabled = True
                self.backend.gate = gate
                attach = getattr(self.driver.actuator, "attach_idle_gate", None)
                if attach is not None:
                    attach(gate)
                if isinstance(rec, ProcessRecorder):  # the records are built with the loop's sampler and scorer
                    rec.start(kw["reference"], kw.get("score"))  # (the table's fork: the writer's batches are sampled)
                    rec.defer_to_idle()  # its batches are pickled in the loop's sleep, not inside a step
                    self.backend.idle_work.append(rec.idle)
                elif rec is not None:
                    sink = ThreadedRecorder(rec, self.config.deadline.record_queue_steps, gate=gate)
                    kw["recorder"] = sink
                sys.setswitchinterval(SWITCH_INTERVAL_S)
                preload(kw.get("mpc"))
                # the heap built so far (models, solvers, libraries) is never collected again during the run:
                # a full collection then walks only what the run allocates
                gc.collect()
                gc.freeze()
                frozen = True
                self.monitor.probe = StallProbe().open()  # what each step lost (this is the control thread)
                # every thread of the control process (the driver's receiver too: it hands the interpreter
                # lock to the loop on the same CPU) on the control CPUs; after the writer's fork (it pins itself)
                pinned, why = pin(self.config.deadline.control_cpus)
                if why:
                    self.monitor.note(why)
                saved, why = raise_priority(self.config.deadline.realtime_priority)
                if why:
                    self.monitor.note(why)
                # the frames that arrived before the run (the resting catheter since the driver connected, seconds of
                # them) are not the run's: its first step would take them all (15-43 ms of filter updates); the
                # simulated-time loop starts without any either
                self.camera_before_run = len(self.driver.camera.poll(self.driver.actuator.now()))
            run = run_loop(monitor=self.monitor, **kw)
        finally:
            if self.monitor.probe is not None:
                self.monitor.probe.close()
            restore(saved)
            unpin(pinned)
            if frozen:
                gc.unfreeze()
            sys.setswitchinterval(old)
            self.backend.idle_work.clear()
            if self.backend.gate is not None:
                self.backend.gate.release()
                self.backend.gate = None
            try:
                if sink is not None:
                    sink.close()
            finally:
                self.driver.close()
        if self.reference is not None:
            run.timing = replace(run.timing, reference_table=(self.reference.hits, self.reference.misses),
                                 camera_before_run=self.camera_before_run + self.monitor.camera_warm_up)
        if sink is not None:
            run.timing = replace(run.timing, record_dropped=sink.dropped, record_written=sink.written,
                                 record_ungated=sink.ungated)
        elif isinstance(rec, ProcessRecorder) and self.config.realtime:  # (written: once the recording is closed)
            rec.flush()
            run.timing = replace(run.timing, record_dropped=rec.dropped, record_written=rec.sent,
                                 record_writer="process", record_handoffs=rec.handoff_summary())
        return run
