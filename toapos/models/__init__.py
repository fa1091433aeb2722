"""The generative side: what the world does (geometry, measurements, noise, motion, campaigns)."""
