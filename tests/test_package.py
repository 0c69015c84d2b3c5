"""The package itself: what importing it does to Open3D's start."""
import subprocess
import sys


def test_open3d_starts_without_its_plotting_helpers_and_they_still_work():
    script = (
        "import sys\n"
        "import o3dface, open3d as o3d\n"
        "skipped = not any(name in sys.modules for name in ('dash', 'plotly'))\n"
        "cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector([[0, 0, 0], [1, 0, 0], [0, 1, 0]]))\n"
        "figure = o3d.visualization.get_plotly_fig([cloud])\n"
        "print(skipped, type(figure).__name__, len(figure.data))\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["True", "Figure", "1"]
