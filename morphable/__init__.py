"""Face models behind one interface (``FaceModel``): the built-in MakeHuman head and a FLAME loader."""
