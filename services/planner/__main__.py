"""``python -m services.planner``: run the planner service alone (also ``mopp planner``)."""

from services.planner.service import main

if __name__ == "__main__":
    raise SystemExit(main())
