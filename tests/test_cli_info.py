"""``hybrid-felan info``: an unknown robot name lists the valid ones; a URDF path works."""

from hybrid_felan.tools.cli import main


def test_info_unknown_robot_lists_valid_names(capsys):
    assert main(["info", "spot"]) == 2
    err = capsys.readouterr().err
    assert "unknown robot 'spot'" in err and "b1_z1" in err and "anymal_kinova" in err


def test_info_from_urdf_path(robots, capsys):
    path = str(robots["go2"].urdf_path)
    assert main(["info", path, "--floating-base"]) == 0
    out = capsys.readouterr().out
    assert "nv=18" in out and "FL" in out
