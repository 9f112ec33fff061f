"""``poker-robot``: every service in one process."""
from services.core.cli import not_built

main = not_built("poker-robot")
