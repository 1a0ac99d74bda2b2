"""Perception (§3): occupancy grid, segmentation into parts, superquadric fits, primitive classes."""
