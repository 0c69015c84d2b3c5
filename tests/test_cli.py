"""The command line: one-line errors with exit code 2, help for each command, a small run."""
import pytest

from o3dface.cli import main


def _one_line_error(capsys, argv):
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("o3dface: error: ")
    return err[0]


def test_bad_subject_path_is_one_line_naming_it(tmp_path, capsys):
    missing = tmp_path / "nobody"
    line = _one_line_error(capsys, ["synth", "--subject", str(missing), "--out", str(tmp_path / "out")])
    assert str(missing) in line
    assert not (tmp_path / "out").exists()


def test_bad_size_is_one_line_naming_the_option(tmp_path, capsys):
    line = _one_line_error(capsys, ["synth", "--subject", "ict:1", "--size", "64xfoo", "--out", str(tmp_path / "o")])
    assert "--size" in line and "64xfoo" in line


def test_non_empty_out_folder_is_refused_in_one_line(tmp_path, capsys):
    (tmp_path / "mine.txt").write_text("keep")
    line = _one_line_error(capsys, ["synth", "--subject", "ict:1", "--views", "1", "--size", "32x32",
                                    "--out", str(tmp_path)])
    assert str(tmp_path) in line
    assert (tmp_path / "mine.txt").read_text() == "keep"


def test_unknown_option_is_one_line(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["synth", "--frobnicate"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_missing_mesh_for_render_names_the_file(tmp_path, capsys):
    line = _one_line_error(capsys, ["render", str(tmp_path / "head.obj"), "--out", str(tmp_path / "snaps")])
    assert str(tmp_path / "head.obj") in line


@pytest.mark.parametrize("command", [[], ["synth"], ["render"]])
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(command + ["--help"])
    assert exit_info.value.code == 0
    assert "usage: o3dface" in capsys.readouterr().out


def test_synth_writes_a_dataset_and_reports_progress(tmp_path, capsys):
    assert main(["synth", "--subject", "ict:2", "--views", "2", "--size", "48x40", "--out", str(tmp_path / "d")]) == 0
    captured = capsys.readouterr()
    assert "view 2/2" in captured.err
    assert (tmp_path / "d" / "images" / "view_01.png").is_file() and (tmp_path / "d" / "cameras.json").is_file()


def test_render_writes_snapshots(tmp_path, capsys):
    import open3d as o3d
    mesh_path = tmp_path / "ball.ply"
    o3d.io.write_triangle_mesh(str(mesh_path), o3d.geometry.TriangleMesh.create_sphere(1.0, 12))
    assert main(["render", str(mesh_path), "--out", str(tmp_path / "s"), "--size", "32x32", "--backend", "raycast"]) == 0
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == ["front.png", "profile.png", "three_quarter.png"]
