"""``python -m agents.kalman SCENARIO [--models cv ca] ...``: refit and store the KF noise."""

from agents.kalman.fit_cli import main

raise SystemExit(main())
