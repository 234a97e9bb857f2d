"""``python -m rlselect``."""

from rlselect.cli import main

raise SystemExit(main())
