"""``poker-conductor``: the round conductor service."""
import sys

from .service import main

if __name__ == "__main__":
    sys.exit(main())
