"""``poker-view``: the operator's web page of the cell (``view.host``, ``view.port``, ``view.token``)."""
import sys

from .service import main

if __name__ == "__main__":
    sys.exit(main())
