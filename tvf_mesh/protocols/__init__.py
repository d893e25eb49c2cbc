"""Protocol steps of the paper, pure and compiled; see `core`."""
