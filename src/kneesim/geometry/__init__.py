"""Implant geometry: meshes, the parametric built-in implant, seating, pose and element grids."""
