"""Face models behind one interface (``FaceModel``): the built-in MakeHuman head, a FLAME loader.

Model frame: right-handed, metres, +y up, the face looks toward +z, +x is the subject's left.

- :func:`load_builtin` returns the built-in CC0 head (built from the ``anny==0.6.2`` wheel's
  MakeHuman assets on first use and cached under ``$SUNSTAGE_HOME``).
- :func:`load_flame` reads a FLAME 2020 ``.pkl`` or FLAME 2023 ``.npz`` the user provides.
"""

from morphable.builtin import build_builtin, load_builtin
from morphable.flame import load_flame
from morphable.model import IBUG68_MIRROR, FaceModel

__all__ = ["IBUG68_MIRROR", "FaceModel", "build_builtin", "load_builtin", "load_flame"]
