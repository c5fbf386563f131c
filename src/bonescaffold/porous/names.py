"""The names of the porous architectures, importable without the kernels that build them
(the command line lists them as choices)."""

from __future__ import annotations

#: periodic strut lattices (``porous.lattice``)
UNIT_CELLS = ("simple-cubic", "bcc", "fcc", "octet", "diamond", "tetrahedral", "kelvin")
#: triply periodic minimal surface sheets (``porous.tpms``)
TPMS_KINDS = ("gyroid", "schwarz-p", "schwarz-d", "neovius", "iwp", "fischer-koch-s", "lidinoid")
#: every architecture, in the order the tables list them
ARCHITECTURES = ("voronoi", *UNIT_CELLS, *TPMS_KINDS)

__all__ = ["ARCHITECTURES", "TPMS_KINDS", "UNIT_CELLS"]
