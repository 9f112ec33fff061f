"""Services of the Chinese poker robot cell: arm, camera, detector, strategy, conductor."""
