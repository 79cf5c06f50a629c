"""Entity paths, timelines and series names of a tdscr recording (docs/recording.md lists them).

The writer (sink.py) and the reader (read.py) both take every path from here, so a
recording's layout is defined once. Per-step numeric data are rerun ``Scalars``
(float64: they read back bit for bit); exact values that are not plotted (times, flags,
strings) are ``AnyValues`` components on the same entity; 3-D visuals under ``/world``
are float32 (rerun's Points3D/LineStrips3D) and are for looking, not for computing.
"""

from __future__ import annotations

#: Timelines of every temporal row: the control step (sequence) and the loop's clock (duration, s).
TIMELINE_STEP = "step"
TIMELINE_SIM_TIME = "sim_time"

# --- static (logged once) -------------------------------------------------------------
RUN = "/run"  # AnyValues: task_name, started_utc, application_id, tdscr_version, rerun_version, flush_steps, ...
REPORT = "/run/report"  # TextDocument (text/plain): JSON of the task report (tdscr_ctrl.verdict.TaskReport): task,
#                        phases, scores per phase, targets met / not met, alarms, the lines the command printed
RUN_END = "/run/end"  # AnyValues: status ("completed" | "interrupted: ..." | "error: ..."), steps, ended_utc
DESCRIPTION = "/description"  # TextDocument (text/plain): the description as TOML (description_to_toml)
SETTINGS = {  # TextDocument (text/plain): JSON of each settings dict
    "task": "/settings/task",
    "filter_settings": "/settings/filter",
    "controller_settings": "/settings/controller",
    "plant": "/settings/plant",
}
MODEL_P = "/settings/model_p"  # AnyValues: p (float64 list), names (if given): the estimator's parameter vector
REFERENCE_PATH = "/reference/path"  # AnyValues: path_mm (flattened), columns, corridor_mm; + LineStrips3D at rot=ins=0
WORLD = "/world"  # ViewCoordinates: Z along the catheter axis (distal), right-handed

# --- temporal (one row per step unless said otherwise) ---------------------------------
LOOP = "/loop"  # AnyValues: t_s, wall_time_s, present (bitmask over STEP_ENTITIES), camera (samples arrived),
#                 rejected (samples rejected):
#                 a step is in the run when its /loop row is and every entity its bitmask names has its row
ENCODER = "/encoder"  # Scalars q1_mm, q2_mm, rot_deg, ins_mm; AnyValues t_s (the encoder's own timestamp)
SENT = "/command/sent"  # Scalars q1_mm, q2_mm, rot_deg, ins_mm (what the backend was sent)
REQUESTED = "/command/requested"  # Scalars, steps with a request only
SAFETY = "/command/safety"  # AnyValues clipped (JSON list of limit names), refused (str); steps with either only
SAFETY_LOG = "/log/safety"  # TextLog (WARN) of the same, for the viewer
CAMERA = "/camera/samples"  # one row per camera sample, step = the step it arrived in, sim_time = t_taken_s:
#                             Scalars x_mm, y_mm, phi_deg (NaN for a dropout); AnyValues t_taken_s, t_arrival_s, valid, index
CAMERA_REJECTED = "/camera/rejected"  # one row per sample the estimator rejected, step = when, sim_time = t_taken_s:
#                                      AnyValues t_taken_s, index; TextLog (WARN) for the viewer
EST_POSE = "/estimate/pose"  # Scalars x_mm, y_mm, phi_deg; AnyValues t_s, ok
EST_STD = "/estimate/std"  # Scalars (1-sigma of the pose)
EST_MODEL = "/estimate/model_pose"  # Scalars (encoder-only model prediction)
EST_BIAS = "/estimate/bias"  # Scalars (the filter's model-error states)
EST_CAMERA = "/estimate/camera"  # Scalars used, rejected, dropouts (camera samples this step)
REFERENCE = "/reference/pose"  # Scalars x_mm, y_mm, phi_deg
TRUTH = "/truth/pose"  # Scalars (simulation only)
TENSION = "/tension"  # Scalars T1_N, T2_N
TIP_ERROR = "/error/tip_mm"  # Scalars
HEADING_ERROR = "/error/heading_deg"  # Scalars
INSIDE_CORRIDOR = "/error/inside_corridor"  # Scalars 1 (inside) / 0 (outside)
SOLVER_TIME = "/solver/time_ms"  # Scalars step_ms, qp_ms; AnyValues step_time_s, qp_time_s (exact)
SOLVER_ITERATIONS = "/solver/iterations"  # Scalars
SOLVER_STATUS = "/solver/status"  # AnyValues status (str)
SOLVER_LOG = "/log/solver"  # TextLog (WARN) when the status is not "solved"
TIMING = "/loop/timing"  # Scalars read_ms, estimate_ms, mpc_ms, safety_ms, send_ms, record_ms (the previous
#                         step's), lateness_ms (at send vs the deadline; NaN in simulated time); AnyValues missed
ALARM_LOG = "/log/alarm"  # TextLog (WARN): alarms (deadline streak, device fault and its clearing, clock)
SHAPE_3D = "/world/catheter/shape"  # LineStrips3D: spring-axis points in 3-D (rot/ins of the encoder)
TIP_3D = {  # Points3D: tip positions in 3-D (rot/ins of the step's encoder)
    "truth": "/world/tip/truth",
    "estimate": "/world/tip/estimate",
    "reference": "/world/tip/reference",
    "camera": "/world/tip/camera",
}

#: Per-step entities the reader needs, in bit order of /loop's ``present`` bitmask (append only).
STEP_ENTITIES: tuple[str, ...] = (
    ENCODER, SENT, REQUESTED, SAFETY, EST_POSE, EST_STD, EST_MODEL, EST_BIAS, EST_CAMERA, REFERENCE, TRUTH,
    TENSION, TIP_ERROR, HEADING_ERROR, INSIDE_CORRIDOR, SOLVER_TIME, SOLVER_ITERATIONS, SOLVER_STATUS, SHAPE_3D,
)

#: Series names (static SeriesLines) of each Scalars entity, in the order of the values.
SERIES: dict[str, tuple[str, ...]] = {
    ENCODER: ("q1_mm", "q2_mm", "rot_deg", "ins_mm"),
    SENT: ("q1_mm", "q2_mm", "rot_deg", "ins_mm"),
    REQUESTED: ("q1_mm", "q2_mm", "rot_deg", "ins_mm"),
    CAMERA: ("x_mm", "y_mm", "phi_deg"),
    EST_POSE: ("x_mm", "y_mm", "phi_deg"),
    EST_STD: ("x_mm", "y_mm", "phi_deg"),
    EST_MODEL: ("x_mm", "y_mm", "phi_deg"),
    EST_CAMERA: ("used", "rejected", "dropouts"),
    REFERENCE: ("x_mm", "y_mm", "phi_deg"),
    TRUTH: ("x_mm", "y_mm", "phi_deg"),
    TENSION: ("T1_N", "T2_N"),
    TIP_ERROR: ("tip_error_mm",),
    HEADING_ERROR: ("heading_error_deg",),
    INSIDE_CORRIDOR: ("inside_corridor",),
    SOLVER_TIME: ("step_ms", "qp_ms"),
    SOLVER_ITERATIONS: ("iterations",),
    TIMING: ("read_ms", "estimate_ms", "mpc_ms", "safety_ms", "send_ms", "record_ms", "lateness_ms"),
}

#: Component names as rerun stores them (read.py looks columns up by these).
SCALARS = "Scalars:scalars"
TEXT = "TextDocument:text"
