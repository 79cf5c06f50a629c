"""The hardware-in-the-loop figures as one command: the paper path through the simulated device.

``python -m tdscr_ctrl.rig.measure [--rates 250 500] [--repeat N] [--out docs/results/hil.md]`` plans
the paper path once, then for each control rate (``--repeat`` times: the page gives every run and
the distribution over them, since a wall-clock run's figures vary with the machine) starts the simulated device process
(``python -m tdscr_ctrl.rig.device``, its own process on a free port), follows the path
through the socket driver (rigs/hil_socket.toml, as ``make demo-hil``) and collects what the
run measured: deadline misses N of M, lateness, every stage's median / p99 / max, the whole
step, % inside the corridor and the peak distance to the centre line (the device's truth),
alarms, recording drops, and the machine's load (``uptime`` before and after each run:
deadline figures are only meaningful on an idle machine). It writes a Markdown page with the
targets of issue 15 beside each figure and prints it. Exit status 0 when every run met its
targets (``--strict``: otherwise 1; default 0, the verdict is in the page).
"""

from __future__ import annotations

import argparse
import os
import resource
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..api import closed_loop, load_model, plan
from ..paths import DEFAULT_PLANT
from ..tasks import load_task
from .config import load_rig
from .socket_driver import PORT_ENV

ROOT = Path(__file__).resolve().parents[2]
RIG = ROOT / "rigs" / "hil_socket.toml"
TASK = ROOT / "planners" / "paper_path.toml"

#: issue 15's targets (the 250 Hz ones; the 500 Hz figures are reported against the same)
TARGET_MISSES = 0
TARGET_INSIDE_PCT = 100.0
TARGET_PEAK_MM = 0.5
TARGET_STAGE_P99_MS = 2.0
CONTROLLER_STAGES = ("read", "estimate", "mpc", "safety", "send", "record")
#: the simulated device's SCHED_FIFO priority (as make demo-hil): a device's own controller is not
#: slowed by the host's load; below the control process's (rigs/hil_socket.toml: 50)
DEVICE_PRIORITY = 40


@dataclass(frozen=True)
class HilRun:
    """One rate's run: the timing summary (rig.monitor.TimingSummary), the path score, the load."""

    rate_hz: float
    timing: object
    inside_pct: float
    peak_mm: float
    real_time_factor: float
    uptime_before: str
    uptime_after: str
    recording: str
    reached_end: bool = True  # the reference reached the end of the trajectory (or of ``--duration``)
    cpu: dict | None = None  # CPU seconds of the run: control, writer, device, and the machine (cpu_times)

    @property
    def stage_p99_max_ms(self) -> float:
        v = [self.timing.stage_s[s][1] for s in CONTROLLER_STAGES if np.isfinite(self.timing.stage_s[s][1])]
        return 1e3 * max(v) if v else float("nan")

    @property
    def met(self) -> dict[str, bool]:
        return {"ran to the end": not self.timing.stop and self.reached_end,
                "deadline misses": self.timing.misses <= TARGET_MISSES,
                "inside": self.inside_pct >= TARGET_INSIDE_PCT,
                "peak": self.peak_mm < TARGET_PEAK_MM,
                "stage p99": self.stage_p99_max_ms < TARGET_STAGE_P99_MS}


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "load " + Path("/proc/loadavg").read_text().strip()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def machine_times() -> tuple[float, float, float]:
    """(busy, all, stolen) CPU seconds of every CPU of the machine since boot (/proc/stat; NaN elsewhere;
    stolen: what the hypervisor of a virtual machine gave to others)."""
    try:
        f = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return (float("nan"),) * 3
    tick = os.sysconf("SC_CLK_TCK")
    idle = f[3] + (f[4] if len(f) > 4 else 0)  # idle + iowait
    return ((sum(f[:8]) - idle) / tick, sum(f[:8]) / tick, (f[7] if len(f) > 7 else 0) / tick)


def rt_budget() -> str:
    """Linux's real-time budget: sched_rt_runtime_us of sched_rt_period_us ("" where unknown)."""
    try:
        k = Path("/proc/sys/kernel")
        return f"{int((k / 'sched_rt_runtime_us').read_text())} us of every {int((k / 'sched_rt_period_us').read_text())} us"
    except (OSError, ValueError):
        return ""


def _cpu_s(ru) -> float:
    return ru.ru_utime + ru.ru_stime


def device_cpus() -> str:
    """The simulated device's CPUs: the rig's helper_cpus (the core the loop leaves), "" when it has none."""
    return ",".join(map(str, load_rig(RIG).deadline.helper_cpus))


def run_at(rate_hz: float, model, plan, logs: Path, duration_s: float | None) -> HilRun:
    """Start the device process, follow the plan through it at ``rate_hz``, stop the device."""
    port = free_port()
    dev = subprocess.Popen([sys.executable, "-m", "tdscr_ctrl.rig.device", "--plant", str(DEFAULT_PLANT),
                            "--port", str(port), "--max-s", "3600", "--realtime-priority", str(DEVICE_PRIORITY),
                            "--cpus", device_cpus()],
                           stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    self0, kids0, m0 = _cpu_s(resource.getrusage(resource.RUSAGE_SELF)), \
        _cpu_s(resource.getrusage(resource.RUSAGE_CHILDREN)), machine_times()
    t0 = time.perf_counter()
    old = os.environ.get(PORT_ENV)
    os.environ[PORT_ENV] = str(port)
    try:
        before = uptime()
        res = closed_loop(model, plan, rig=str(RIG), control_rate_hz=rate_hz, logs=logs, duration_s=duration_s)
        after = uptime()
        wall, m1 = time.perf_counter() - t0, machine_times()
        self1, kids1 = _cpu_s(resource.getrusage(resource.RUSAGE_SELF)), \
            _cpu_s(resource.getrusage(resource.RUSAGE_CHILDREN))  # (the writer process has been joined)
    finally:
        if old is None:
            os.environ.pop(PORT_ENV, None)
        else:
            os.environ[PORT_ENV] = old
        try:
            dev.wait(10.0)  # the host said bye: the device ends by itself
        except subprocess.TimeoutExpired:
            dev.terminate()
            dev.wait(10.0)
    kids2 = _cpu_s(resource.getrusage(resource.RUSAGE_CHILDREN))
    cpu = {"wall_s": wall, "control_s": self1 - self0, "writer_s": kids1 - kids0, "device_s": kids2 - kids1,
           "machine_busy_s": m1[0] - m0[0], "machine_s": m1[1] - m0[1], "machine_stolen_s": m1[2] - m0[2]}
    sc = res.path_score
    r = res.follow.run
    end_s = plan.trajectory.duration_s if duration_s is None else min(duration_s, plan.trajectory.duration_s)
    t_ref = np.asarray(r.t_ref_s, dtype=float)
    reached = bool(t_ref.size and t_ref[-1] >= end_s - 1.5 / rate_hz)
    return HilRun(rate_hz, r.timing, float(sc.inside_pct) if sc else float("nan"),
                  float(sc.centre_max_mm) if sc else float("nan"),
                  res.simulated_s / r.wall_s if r.wall_s > 0 else float("nan"), before, after, res.follow.recording,
                  reached, cpu)


def _ms(v: float) -> str:
    return f"{1e3 * v:.2f}" if np.isfinite(v) else "-"


def _label(run: HilRun, runs: list[HilRun]) -> str:
    """A run's column name: its rate, and which of that rate's runs it is when there are several."""
    same = [r for r in runs if r.rate_hz == run.rate_hz]
    return f"{run.rate_hz:g} Hz" if len(same) == 1 else f"{run.rate_hz:g} Hz ({same.index(run) + 1}/{len(same)})"


def page(runs: list[HilRun], plan_s: float, command: str) -> str:
    """The Markdown page of the runs."""
    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    out = ["# Hardware in the loop: the paper path through the simulated device", "",
           f"Measured by `{command}` (commit {commit or 'unknown'}): the paper path (planners/paper_path.toml) "
           "followed through the socket driver (rigs/hil_socket.toml) against the simulated device process "
           "(`python -m tdscr_ctrl.rig.device`, models/plants/default.toml), on the wall clock. Scored on the "
           "device's truth (the controller saw encoders and camera only). Deadline figures depend on the load "
           "of the machine: its `uptime` before and after each run is given.", "",
           f"Planning the path (before the runs): {plan_s:.2f} s.", "",
           "| | " + " | ".join(_label(r, runs) for r in runs) + " | target |",
           "|---|" + "---|" * len(runs) + "---|"]

    def row(name, cells, target):
        out.append(f"| {name} | " + " | ".join(cells) + f" | {target} |")

    row("run", [f"ended by a device fault: {r.timing.stop}" if r.timing.stop else
                ("to the end of the path" if r.reached_end else "cut short: the reference did not reach the end")
                for r in runs], "to the end")
    row("deadline misses", [f"{r.timing.misses} of {r.timing.steps}" for r in runs], f"{TARGET_MISSES}")
    row("misses: the step's own work a period or more / begun late after a long step",
        [f"{r.timing.misses - r.timing.misses_carried} / {r.timing.misses_carried}" for r in runs], "")
    row("misses replayed from the stage times: as measured / only the controller's computation (estimate + mpc) / "
        "all but it", [" / ".join(str(r.timing.attribution[k][0]) for k in ("replayed", "controller_only",
                                                                          "without_controller"))
                       if r.timing.attribution else "-" for r in runs], "")
    row("steps whose controller computation alone took a period or more",
        [str(r.timing.attribution.get("controller_over_period", "-")) for r in runs], "0")
    row("longest miss streak / steps held on a streak / held for beginning late",
        [f"{r.timing.longest_streak} / {r.timing.streak_holds} / {r.timing.late_holds}" for r in runs], "")
    row("schedule re-based (slips)", [f"{r.timing.slips} ({r.timing.slip_s:.2f} s)" for r in runs], "")
    row("lateness at send p50 / p99 / max (ms)", ["{} / {} / {}".format(*map(_ms, r.timing.lateness_s)) for r in runs],
        "< 0")
    for s in CONTROLLER_STAGES:
        row(f"stage {s} p50 / p99 / max (ms)", ["{} / {} / {}".format(*map(_ms, r.timing.stage_s[s])) for r in runs],
            f"p99 < {TARGET_STAGE_P99_MS:g}")
    row("whole step p50 / p99 / max (ms)", ["{} / {} / {}".format(*map(_ms, r.timing.step_s)) for r in runs],
        "< period")
    row("inside the corridor (follow phase)", [f"{r.inside_pct:.2f} %" if np.isfinite(r.inside_pct) else "no follow phase"
                                               for r in runs], f"{TARGET_INSIDE_PCT:g} %")
    row("peak distance to the centre line", [f"{r.peak_mm:.3f} mm" for r in runs], f"< {TARGET_PEAK_MM:g} mm")
    row("alarms (deadline episodes / streaks; device fault episodes / onsets)",
        [f"{len(r.timing.alarms)} ({r.timing.streak_episodes} / {r.timing.streaks}; {r.timing.fault_episodes} / "
         f"{r.timing.faults})" for r in runs], "")
    row("recording: written / dropped steps", [f"{r.timing.record_written} / {r.timing.record_dropped}"
                                                for r in runs], "")
    row("simulated / wall time", [f"{r.real_time_factor:.2f} x" for r in runs], "1 x")
    row("verdict", ["MET" if all(r.met.values()) else "NOT MET (" + ", ".join(k for k, v in r.met.items() if not v)
                    + ")" for r in runs], "")
    rates = sorted({r.rate_hz for r in runs})
    if len(runs) > len(rates):
        out += ["", "Over the runs of each rate:", ""]
        for rate in rates:
            rs = [r for r in runs if r.rate_hz == rate]
            miss, peak = [r.timing.misses for r in rs], [r.peak_mm for r in rs]
            out.append(f"- {rate:g} Hz, {len(rs)} runs: deadline misses {', '.join(map(str, miss))} (median "
                       f"{np.median(miss):g}, max {max(miss)}); peak {', '.join(f'{v:.3f}' for v in peak)} mm (median "
                       f"{np.median(peak):.3f}, max {max(peak):.3f}); every target met in "
                       f"{sum(all(r.met.values()) for r in rs)} of {len(rs)}")
    budget = rt_budget()
    out += ["", "What stalled the control thread (rig/stalls.py, per step"
            + (f"; real-time tasks may run {budget} on each CPU" if budget else "") + "):", ""]
    for r in runs:
        out += [f"- {_label(r, runs)}: " + "; ".join(r.timing.stall_lines()) if r.timing.stalls else
                f"- {_label(r, runs)}: not probed"]
    out += ["", "Load of the machine (`uptime`) and CPU time of the run (s; the machine: every CPU, "
                "the other engineers' processes included):", ""]
    for r in runs:
        c = r.cpu or {}
        cpu = (f"; wall {c['wall_s']:.1f}, control process {c['control_s']:.1f}, writer {c['writer_s']:.1f}, "
               f"device {c['device_s']:.1f}, the machine busy {c['machine_busy_s']:.1f} of {c['machine_s']:.1f} "
               f"(stolen by the hypervisor {c['machine_stolen_s']:.1f})"
               if c else "")
        out.append(f"- {_label(r, runs)}: before `{r.uptime_before}`; after `{r.uptime_after}`{cpu}")
    out.append("")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tdscr_ctrl.rig.measure", description=__doc__.split("\n\n")[0])
    p.add_argument("--rates", type=float, nargs="+", default=[250.0, 500.0], help="control rates [Hz]")
    p.add_argument("--out", default=str(ROOT / "docs" / "results" / "hil.md"), help="the page to write")
    p.add_argument("--logs", default="logs", help="folder of the runs' recordings")
    p.add_argument("--duration", type=float, default=None, help="stop each run after this long [s] (default: the path)")
    p.add_argument("--repeat", type=int, default=1, help="runs per rate (the page gives each and their distribution)")
    p.add_argument("--strict", action="store_true", help="exit 1 when a run misses a target")
    args = p.parse_args(argv)
    if args.repeat < 1:
        p.error(f"--repeat must be at least 1, got {args.repeat}")

    model = load_model()
    t0 = time.perf_counter()
    pl = plan(model, load_task(TASK))
    plan_s = time.perf_counter() - t0
    runs = []
    for rate in args.rates:
        for k in range(args.repeat):
            print(f"[hil] {rate:g} Hz ({k + 1} of {args.repeat}) ...", file=sys.stderr, flush=True)
            runs.append(run_at(rate, model, pl, Path(args.logs), args.duration))
    cmd = "python -m tdscr_ctrl.rig.measure" + ("" if argv is None else " " + " ".join(argv))
    text = page(runs, plan_s, cmd if argv is not None else "python -m tdscr_ctrl.rig.measure " + " ".join(sys.argv[1:]))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)
    print(f"written: {args.out}", file=sys.stderr)
    return 0 if (not args.strict or all(all(r.met.values()) for r in runs)) else 1


if __name__ == "__main__":
    sys.exit(main())
