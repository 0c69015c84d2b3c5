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


@pytest.mark.parametrize("command", [
    ["reconstruct", "DATA"], ["evaluate", "DATA/head.ply", "--scan", "DATA/scan.ply", "--landmarks", "DATA/l.json"],
    ["synth", "--subject", "sample"], ["calibrate", "DATA"], ["render", "DATA/head.obj"], ["demo"]])
@pytest.mark.parametrize("where", ["file", "inside_file"])
def test_out_that_is_a_file_is_refused_before_any_work(tmp_path, capsys, command, where):
    """--out naming an existing file (or a path under one) is one line and exit code 2, checked
    before any input is read: the inputs named here do not even exist. The file is untouched."""
    existing = tmp_path / "taken"
    existing.write_text("keep")
    out = existing if where == "file" else existing / "sub" / "out"
    if command[0] == "calibrate" and where == "inside_file":
        out = existing / "cameras.json"
    argv = [part.replace("DATA", str(tmp_path / "data")) for part in command] + ["--out", str(out)]
    line = _one_line_error(capsys, argv)
    if command[0] == "calibrate" and where == "file":
        assert "data" in line  # a file is what calibrate writes: the missing input is the error
    else:
        assert line.endswith(f"{out}: exists and is not a folder" if out == existing
                             else f"{out}: {existing} exists and is not a folder")
    assert existing.read_text() == "keep"


def test_calibrate_out_that_is_a_folder_is_refused(tmp_path, capsys):
    line = _one_line_error(capsys, ["calibrate", str(tmp_path / "data"), "--out", str(tmp_path)])
    assert f"{tmp_path}: is a folder" in line
