"""D³Fields services: each sub-package is one process (config → session → subscribe → core → publish)."""
