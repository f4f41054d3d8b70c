"""``python3 -m str_driver.bagio recover SRC DST`` (see :mod:`.recovery`)."""

from .recovery import main

raise SystemExit(main())
