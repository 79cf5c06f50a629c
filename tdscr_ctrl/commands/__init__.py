"""One module per ``tdscr`` subcommand (see tdscr_ctrl/cli.py).

A command imports the light parts of the library at its top; the heavy ones (CasADi, the
solvers, rerun: the model, IK, planning, the loop, calibration) inside ``run``, so that
``tdscr VERB --help`` and a bad option answer at once.
"""
