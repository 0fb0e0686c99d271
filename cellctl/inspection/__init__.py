"""After-pass captures to a residue map on the surface model, and rework plans over what remains.

Pure functions over numpy arrays and small frozen dataclasses: ``color`` (sRGB, linear RGB,
CIELAB), ``classify`` (references, shading, per-texel classes on the surface), ``residue``
(regions, min-area filter, margin), ``rework`` (the rework plan through the planner's public
entry), ``picture`` (residue.png). docs/inspection.md describes the method and its figures.
"""
