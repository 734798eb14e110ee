"""Contracts shared by every D³Fields service (messages, codec, keys, bus, config) and the pure core."""
