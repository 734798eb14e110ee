"""Fusion service: frame sets (RgbdFrame + InstanceMasks of every camera) → fused field → KeypointSet."""
