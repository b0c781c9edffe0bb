"""Capture: turn phone photos, robot recordings and the simulated rig into image shard sets.

Submodules import their heavy dependencies (trimesh, embreex, cv2) inside the functions that need
them, so importing this package stays light.
"""
