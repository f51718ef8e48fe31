"""Standard file formats the platform writes for other tools: the 3DGS ``.ply`` (:mod:`.ply`), COLMAP text
models (:mod:`.colmap`) and nerfstudio ``transforms.json`` (:mod:`.nerfstudio`)."""
