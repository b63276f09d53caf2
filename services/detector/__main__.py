"""``python -m services.detector``: run the detector service alone (also ``mopp detector``)."""

from services.detector.service import main

if __name__ == "__main__":
    raise SystemExit(main())
