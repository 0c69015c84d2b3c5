"""Binary glTF 2.0 (.glb) export of a textured TriangleMesh.

Open3D writes glTF without UVs or textures, so this writes the file itself: one mesh,
one primitive (positions, normals, one UV set or vertex colours, 32-bit indices), one
material whose base colour is the mesh's texture embedded as PNG. glTF needs one UV per vertex, so a
vertex is split where its corners carry different UVs (along the texture's seam).
The file passes the Khronos glTF validator without errors or warnings
(tests/test_gltf.py): vertices no triangle uses and triangles with a repeated corner
are left out.
"""
from __future__ import annotations

import json
import struct

import numpy as np
import open3d as o3d

from ..errors import MeshError
from ..io import texture_png

_FLOAT, _UINT = 5126, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


def glb_bytes(mesh: o3d.geometry.TriangleMesh) -> bytes:
    """The .glb file of `mesh`: textured when it has UVs and a texture, else plain."""
    attributes, indices, image = gltf_arrays(mesh)
    return _pack(attributes, indices, image)


def gltf_arrays(mesh: o3d.geometry.TriangleMesh) -> tuple[dict[str, np.ndarray], np.ndarray, bytes | None]:
    """`mesh` as glTF holds it: attributes POSITION, NORMAL (n, 3) and, when textured,
    TEXCOORD_0 (n, 2) with v running down the image, else COLOR_0 (n, 3) in [0, 1] when
    it has vertex colours; indices (m, 3) uint32; the texture as PNG bytes (None when
    untextured)."""
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    if len(F) == 0:
        raise MeshError(None, "cannot export a mesh with no triangles to glTF")
    textured = mesh.has_triangle_uvs() and any(not t.is_empty() for t in mesh.textures)
    # The validator flags triangles with a repeated corner, and the zero normal of a
    # vertex no triangle uses is an error: write neither.
    kept = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])
    if not kept.any():
        raise MeshError(None, "cannot export a mesh whose triangles are all degenerate to glTF")
    corners = F[kept].ravel()
    keys = corners[:, None]
    if textured:
        corner_uv = np.asarray(mesh.triangle_uvs).reshape(-1, 3, 2)[kept].reshape(-1, 2)
        keys = np.column_stack([corners, np.round(corner_uv * 2 ** 20)])
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    source, indices = corners[first], inverse.reshape(-1, 3)
    uv = corner_uv[first] * [1.0, -1.0] + [0.0, 1.0] if textured else None  # glTF's v runs down the image
    mesh = o3d.geometry.TriangleMesh(mesh)
    mesh.compute_vertex_normals()
    attributes = {"POSITION": V[source], "NORMAL": np.asarray(mesh.vertex_normals)[source]}
    if uv is not None:
        attributes["TEXCOORD_0"] = uv
    elif mesh.has_vertex_colors():
        attributes["COLOR_0"] = np.clip(np.asarray(mesh.vertex_colors)[source], 0.0, 1.0)
    image = texture_png(next(np.asarray(t) for t in mesh.textures if not t.is_empty())) if textured else None
    return attributes, indices.astype(np.uint32), image


def _pack(attributes: dict[str, np.ndarray], indices: np.ndarray, image: bytes | None) -> bytes:
    """Assemble the JSON chunk and the binary chunk of the .glb."""
    blobs, views, accessors = [], [], []

    def add(data: bytes, target: int | None) -> int:
        offset = sum(len(b) for b in blobs)
        blobs.append(data + b"\0" * (-len(data) % 4))
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(data),
                      **({"target": target} if target else {})})
        return len(views) - 1

    layout = {}
    for name, values in attributes.items():
        values = np.ascontiguousarray(values, dtype=np.float32)
        view = add(values.tobytes(), _ARRAY_BUFFER)
        accessors.append({"bufferView": view, "componentType": _FLOAT, "count": len(values),
                          "type": f"VEC{values.shape[1]}", "min": values.min(0).tolist(),
                          "max": values.max(0).tolist()})
        layout[name] = len(accessors) - 1
    view = add(indices.ravel().tobytes(), _ELEMENT_ARRAY_BUFFER)
    accessors.append({"bufferView": view, "componentType": _UINT, "count": int(indices.size), "type": "SCALAR"})
    primitive = {"attributes": layout, "indices": len(accessors) - 1, "mode": 4, "material": 0}
    material = {"pbrMetallicRoughness": {"metallicFactor": 0.0, "roughnessFactor": 1.0}, "doubleSided": False}
    doc = {"asset": {"version": "2.0", "generator": "o3dface"}, "scene": 0, "scenes": [{"nodes": [0]}],
           "nodes": [{"mesh": 0}], "meshes": [{"primitives": [primitive]}], "materials": [material],
           "accessors": accessors, "bufferViews": views}
    if image is not None:
        doc["images"] = [{"bufferView": add(image, None), "mimeType": "image/png"}]
        doc["samplers"] = [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}]
        doc["textures"] = [{"source": 0, "sampler": 0}]
        material["pbrMetallicRoughness"]["baseColorTexture"] = {"index": 0}
    binary = b"".join(blobs)
    doc["buffers"] = [{"byteLength": len(binary)}]
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(text), 0x4E4F534A) + text
            + struct.pack("<II", len(binary), 0x004E4942) + binary)
