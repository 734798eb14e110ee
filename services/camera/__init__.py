"""Camera service: publishes RgbdFrame (and, where a backend has them, InstanceMasks) per camera."""
