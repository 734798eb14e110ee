"""A strict test double of Kinova's kortex_api: the real module paths, class names and call signatures,
backed by the simulated Gen3 in tests/fake_kortex/fake_gen3.py. Only tests put it on sys.path."""
