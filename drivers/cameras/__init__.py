"""Cameras: OpenCV devices, a synthetic renderer of the simulated shelf, still images."""
