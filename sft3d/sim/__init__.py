"""A procedural LiDAR sequence simulator with exact ground truth, written as a SemanticKITTI tree.

``sensor``: the spinning 64-beam model; ``geometry``: ray / primitive intersections; ``ground``: the
street's height and class raster; ``scene``: streets, buildings, vegetation, parked and moving agents;
``render``: one scan (z-buffer, noise, dropouts, spurious returns, intensity); ``writer``: sequences on disk.
"""
