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

The public face (:mod:`tdscr_ctrl.api`), ``import tdscr_ctrl as td``::

    td.load_model(path, variant)  td.load_plant(path, seed)  td.fk(model, q1_mm, q2_mm)
    td.solve_ik(model, x_mm=, phi_deg=)  td.plan(model, task_or_targets)
    td.closed_loop(model, plan, plant=, record=, duration_s=)  -> LoopResult
    td.open_loop(model, plan, plant=)  -> LoopRun (the plan's inputs, no feedback)
    td.simulate(plant, n_poses)  td.calibrate(data, model, out=)  td.predict(model, data)
    td.read_run(path)  td.plot_run(run, png)  td.export_csv(run, csv)
    td.TdscrError and its kinds (DescriptionError, DataError, InputError, SolverError,
    UnreachableError, ActuatorError)

The errors are imported with the package; the API names load :mod:`tdscr_ctrl.api` (and
with it CasADi, the solvers and rerun, ~2 s) on first use, through the module's
``__getattr__``, so that ``import tdscr_ctrl`` and the ``tdscr`` command stay fast.
"""

import os as _os

_os.environ.setdefault("RERUN_ANALYTICS", "false")  # the project never writes rerun analytics

from . import errors as _errors_module  # noqa: E402  (the project's errors: cheap, always there)

#: every exception class of :mod:`tdscr_ctrl.errors`, as ``td.<Name>``
_errors = tuple(n for n, v in vars(_errors_module).items()
                if isinstance(v, type) and issubclass(v, Exception) and v.__module__ == _errors_module.__name__)
globals().update({n: getattr(_errors_module, n) for n in _errors})

__version__ = "0.1.0"

_API = ("FKResult", "LoopResult", "calibrate", "closed_loop", "export_csv", "fk", "load_model", "load_plant",
        "open_loop", "plan", "plot_run", "predict", "read_data", "read_run", "simulate", "solve_ik", "write_measured")
__all__ = [*_API, *_errors, "__version__"]


def __getattr__(name: str):
    """The API names, imported from :mod:`tdscr_ctrl.api` on first use (see the docstring)."""
    if name in _API:
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'tdscr_ctrl' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_API))
