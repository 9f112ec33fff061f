"""Shared code of every service: cards, config, errors, the Zenoh service helper."""
