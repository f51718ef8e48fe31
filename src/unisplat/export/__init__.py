"""Standard file formats the platform writes for other tools: the 3DGS ``.ply`` (:mod:`.ply`), COLMAP text
models (:mod:`.colmap`), nerfstudio ``transforms.json`` (:mod:`.nerfstudio`), and the encoder alone for
policy-learning code (:mod:`.encoder`, ``unisplat export``; loading it imports only torch and safetensors)."""
