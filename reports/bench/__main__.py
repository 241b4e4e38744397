"""``python -m reports.bench`` (``make bench``)."""

from . import main

raise SystemExit(main())
