"""What is done with a trained run besides training it: metrics, rendering views, images and
videos, the eval JSON, heat maps, peak memory, and the run's scene description."""
