"""open3d without its visualisation package: the tensor core and ``t.geometry`` only.

``import open3d`` (0.20) runs ``import open3d.visualization``, whose ``draw_plotly`` imports
dash and plotly: about 0.4 s of CPU of open3d's ~0.8 s import here, in every process that
queries a distance, although spineflow never draws. :func:`open3d` imports the package with a
placeholder standing in for ``open3d.visualization`` while open3d's ``__init__`` runs, then
removes the placeholder, so a later ``import open3d.visualization`` (by anyone) still imports
the real package. Everything spineflow uses (``open3d.core``, ``open3d.t.geometry``) comes from
the compiled ``open3d.pybind`` module, which is imported as usual.
"""

from __future__ import annotations

import sys
import types
from typing import Any

_VISUALIZATION = "open3d.visualization"


def open3d() -> Any:
    """The ``open3d`` module, imported without ``open3d.visualization`` if not yet imported."""
    loaded = sys.modules.get("open3d")
    if loaded is not None:
        return loaded
    placeholder = types.ModuleType(_VISUALIZATION)
    placeholder.__doc__ = "stand-in while spineflow imports open3d (see spineflow.geometry._open3d)"
    previous = sys.modules.setdefault(_VISUALIZATION, placeholder)
    try:
        import open3d as module
    finally:
        if previous is placeholder and sys.modules.get(_VISUALIZATION) is placeholder:
            del sys.modules[_VISUALIZATION]
    if getattr(module, "visualization", None) is placeholder:
        delattr(module, "visualization")
    return module
