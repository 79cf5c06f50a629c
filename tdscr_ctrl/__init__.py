"""tdscr-ctrl: model, control and calibration of a tendon-driven steerable catheter robot.

Data flow (dependencies point one way: everything takes a model; the model imports
none of them; only ``recording`` imports rerun)::

    models/*.toml ──description──> Description ──model.build_model──> CatheterModel
                                                   (CasADi: friction-aware cells,
                                                    effects as parameters p)
                                                        │
       ┌──────────────┬──────────────┬─────────────────┼───────────────┬──────────────┐
       ▼              ▼              ▼                 ▼               ▼              ▼
      ik          trajopt          mpc            estimation        plant        calibration
   (Ipopt,       (Opti +       (linearise,       (filterpy:       (truth desc,   (fit, hold out,
   paper's       Ipopt)        OSQP QP)          encoders+model   servo, hidden  effect search,
   Newton,                                       ⊕ camera)        effects,       refit, report)
   fast)                                                          sensors)           ▲
                                                                                     │
    planners/*.toml ─tasks─> reference ─> mpc ─> SafeActuator ─> Actuator (plant or │
                                          ▲        (limits)      lab driver)        │
                                          │                          │ encoders,    │
                                      estimation <───────────────────┘ camera       │
                                          │                                         │
                          loop ──StepRecord──> recording (rerun .rrd in logs/) ─────┘
                                               inspect / replay / view / CSV export

Frames, units and signs are in :mod:`tdscr_ctrl.conventions`; everything a user sees
is in mm and degrees, the model inside is SI.
"""

import os as _os

_os.environ.setdefault("RERUN_ANALYTICS", "false")  # the project never writes rerun analytics

__version__ = "0.1.0"
