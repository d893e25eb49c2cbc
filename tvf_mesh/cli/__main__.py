"""`python -m tvf_mesh.cli ARGS` (the swarm's child processes are started this way)."""

from tvf_mesh.cli import main

raise SystemExit(main())
