"""``python -m services.fleet``: run the fleet map service alone (also ``mopp fleet``)."""

from services.fleet.service import main

if __name__ == "__main__":
    raise SystemExit(main())
