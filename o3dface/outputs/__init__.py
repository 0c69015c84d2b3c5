"""A reconstruction in other programs' formats: `gltf` (binary glTF with its texture)
and `colmap_text` (a COLMAP text model of the cameras and tracks)."""
