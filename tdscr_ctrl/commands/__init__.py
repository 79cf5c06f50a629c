"""One module per ``tdscr`` subcommand (see tdscr_ctrl/cli.py)."""
