"""``python -m services.replay``: the replay publisher (also ``mopp replay``)."""

from services.replay.service import main

if __name__ == "__main__":
    raise SystemExit(main())
