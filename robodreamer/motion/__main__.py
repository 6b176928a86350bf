"""``python -m robodreamer.motion`` — stand-alone motion tools (see :mod:`robodreamer.motion.cli`)."""

from robodreamer.motion.cli import main

raise SystemExit(main())
