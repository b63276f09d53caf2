"""``python -m services.replay.synth``: same as ``mopp synth``."""

from services.replay.synth.cli import main

raise SystemExit(main())
