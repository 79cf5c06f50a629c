"""The command-line interface of ``tdscr follow``: its help text and arguments (the job:
:mod:`tdscr_ctrl.commands.follow`)."""

from __future__ import annotations

from .._options import add_ins_stroke, add_json, add_logs, add_model, add_no_compile, add_plant, add_plot, add_quiet, add_rate_hz, add_seed, add_strict, add_variant, number

DESCRIPTION = (
    "Follow a task (planners/*.toml: a path, rings, aortic-arch targets) in closed loop on a simulated "
    "plant: plan (or read a planned trajectory), then every control step linearise the model at the "
    "estimate, solve the MPC's QP (one persistent OSQP problem), send the first move through the safety "
    "layer, sense encoders and camera, update the Kalman filter, and record. Prints the paper's metrics "
    "measured on the simulation's TRUE tip (the controller sees only encoders and camera), solver "
    "statistics and the recording's path."
)


def add_arguments(p) -> None:
    p.add_argument("task", metavar="TASK", help="task file, e.g. planners/paper_path.toml")
    add_plant(p)
    p.add_argument("--rig", metavar="RIG.toml",
                   help="run on a rig (rigs/*.toml: a driver plug-in, e.g. rigs/hil_socket.toml) instead of --plant")
    add_model(p, help_="the controller's catheter description")
    p.add_argument("--sensors", metavar="FILE.toml",
                   help="what the filter and the supervisor believe about the sensors: the [encoders] / [camera] "
                        "tables of a sensor or plant file, or a rig file's (default: the plant's own, or the rig's); "
                        "the plant draws its data from its own tables either way")
    add_ins_stroke(p)
    add_variant(p, what="the controller's model")
    p.add_argument("--trajectory", metavar="FILE.csv", help="a trajectory written by 'tdscr plan' (default: plan now)")
    add_rate_hz(p)
    add_seed(p)
    p.add_argument("--qp", choices=("osqp", "qpsolvers"), default="osqp",
                   help="QP backend: one persistent OSQP problem, or qpsolvers (a new problem every step)")
    p.add_argument("--duration", type=number("duration_s"), metavar="S", help="stop after this much simulated time [s]")
    add_logs(p)
    add_no_compile(p)
    add_plot(p, "the run (path tasks: the true tip in the corridor; rings, arch: tip pose and errors over time)")
    add_json(p, "the task report (scores per phase, targets, verdict) and the recording's path")
    add_strict(p)
    add_quiet(p)
