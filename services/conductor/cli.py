"""``poker-conductor``."""
from services.core.cli import not_built

main = not_built("poker-conductor")
