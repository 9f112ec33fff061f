"""``poker-sim``: hosts the twin alone."""
from services.core.cli import not_built

main = not_built("poker-sim")
