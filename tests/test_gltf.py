"""head.glb passes the Khronos glTF validator (npm `gltf-validator`, installed by
`make node-deps` into .cache/node_modules) with no errors and no warnings: the textured
sample head, a vertex-coloured head (its colours kept as COLOR_0), and meshes with an unused vertex or a triangle with
a repeated corner (which the writer leaves out)."""
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from o3dface.capture.synth import load_subject
from o3dface.head import load_generic
from o3dface.io import write_mesh

ROOT = Path(__file__).resolve().parents[1]
MODULES = ROOT / ".cache" / "node_modules"
NODE = shutil.which("node")
pytestmark = pytest.mark.skipif(NODE is None, reason="node is not installed")


def validate(paths) -> list[dict]:
    assert (MODULES / "gltf-validator").is_dir(), "gltf-validator missing: run `make node-deps`"
    done = subprocess.run([NODE, str(ROOT / "tests" / "js" / "validate_gltf.js"), str(MODULES), *map(str, paths)],
                          capture_output=True, text=True, timeout=120, check=True)
    return json.loads(done.stdout)


def test_written_heads_have_no_validator_errors_or_warnings(tmp_path):
    generic = load_generic("coarse").mesh
    V, F = np.asarray(generic.vertices), np.asarray(generic.triangles)
    unused = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.vstack([V, [[9.0, 9.0, 9.0]]])),
                                       o3d.utility.Vector3iVector(F))
    repeated = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V),
                                         o3d.utility.Vector3iVector(np.vstack([F, [[0, 0, 1]]])))
    coloured = o3d.geometry.TriangleMesh(generic)
    coloured.vertex_colors = o3d.utility.Vector3dVector(np.random.default_rng(0).random((len(V), 3)))
    meshes = {"textured": load_subject("sample").mesh, "coloured": coloured, "unused": unused, "repeated": repeated}
    paths = [write_mesh(tmp_path / f"{name}.glb", mesh) for name, mesh in meshes.items()]
    for name, issues in zip(meshes, validate(paths)):
        assert (issues["numErrors"], issues["numWarnings"], issues["numInfos"]) == (0, 0, 0), (name, issues["messages"])
    back = o3d.io.read_triangle_mesh(str(tmp_path / "unused.glb"))
    assert len(back.vertices) == len(V) and len(back.triangles) == len(F)
    back = o3d.io.read_triangle_mesh(str(tmp_path / "coloured.glb"))
    np.testing.assert_allclose(np.unique(np.asarray(back.vertex_colors), axis=0),
                               np.unique(np.asarray(coloured.vertex_colors), axis=0), atol=1e-6)
