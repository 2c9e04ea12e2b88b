"""``python -m cerlla``: the command line (:func:`cerlla.cli.main`)."""

from cerlla.cli import main

raise SystemExit(main())
