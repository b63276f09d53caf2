"""``python -m mopp.synth``: same as ``mopp synth``."""

from mopp.synth.cli import main

raise SystemExit(main())
