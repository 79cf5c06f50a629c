"""tdscr-ctrl."""
