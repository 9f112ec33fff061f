"""The operator's web page: ``poker-view``."""
