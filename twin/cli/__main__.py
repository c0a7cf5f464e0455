"""``python -m twin.cli ...``: the ``pcnl-twin`` command (the process rig and the HIL tests start nodes this way)."""

from twin.cli import main

raise SystemExit(main())
