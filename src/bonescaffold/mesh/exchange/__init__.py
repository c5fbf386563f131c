"""Mesh file formats, one reader/writer module per format.

:mod:`.stl` (binary and ASCII in, binary out), :mod:`.obj` (in), :mod:`.ply` (ASCII and
binary in) and :mod:`.threemf` (in and out). They turn bytes into arrays and arrays into
files; :mod:`bonescaffold.mesh.io` chooses the format, validates and scales to mm.
"""
