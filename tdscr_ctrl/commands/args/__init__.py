"""The command-line interface of each verb: its help text and arguments (``DESCRIPTION``,
``add_arguments(parser)``), one module per verb, importing only the option helpers
(:mod:`tdscr_ctrl.commands._options`): ``tdscr VERB --help`` and a bad option never import the
library the verb runs (:mod:`tdscr_ctrl.commands` holds the jobs, ``run(args)``)."""
