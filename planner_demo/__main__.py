"""``python -m planner_demo`` (see `planner_demo.cli`)."""

from planner_demo.cli import main

raise SystemExit(main())
