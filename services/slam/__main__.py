"""``python -m services.slam``: run the slam service alone (also ``mopp slam``)."""

from services.slam.service import main

if __name__ == "__main__":
    raise SystemExit(main())
