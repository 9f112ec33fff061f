"""PyBullet twin of the cell, card-face rendering, and the TM controller emulator."""
