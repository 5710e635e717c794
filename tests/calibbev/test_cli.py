from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from calibbev import __version__
from calibbev.cli import main


def test_help_and_version_from_the_console_script():
    exe = Path(sys.executable).with_name("calibbev")
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, check=True)
    assert "usage: calibbev" in out.stdout and "rig" in out.stdout
    out = subprocess.run([sys.executable, "-m", "calibbev", "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == f"calibbev {__version__}"


def test_rig_validate_and_schema(capsys, rigs_dir):
    assert main(["rig", "validate", str(rigs_dir / "synthetic_surround6.json")]) == 0
    out = capsys.readouterr().out
    assert "cam_back_left" in out and "valid" in out
    assert main(["rig", "schema"]) == 0
    assert json.loads(capsys.readouterr().out)["title"] == "Rig"


def test_rig_validate_bad_file_exits_nonzero_with_reason(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "x", "sensors": [{"id": "l", "type": "lidar", "frame_id": "l",
                                                         "extrinsic": {"parent": "base_link"}}]}))
    assert main(["rig", "validate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "sensors[0].extrinsic.translation: Field required" in err


def test_rig_convert_round_trip(tmp_path, rigs_dir):
    from calibbev.rig import Rig

    src = rigs_dir / "nuscenes_n015.json"
    out = tmp_path / "ns.json"
    assert main(["rig", "convert", str(src), "--to", "nuscenes", "--out", str(out)]) == 0
    back = tmp_path / "back.json"
    assert main(["rig", "convert", str(out), "--from", "nuscenes", "--to", "calibbev", "--out", str(back)]) == 0
    a, b = Rig.load(src), Rig.load(back)
    for s in a.sensors:
        assert abs(a.base_T(s.id) - b.base_T(s.id)).max() < 1e-9
    assert main(["rig", "convert", str(src), "--to", "nope"]) == 2


def test_set_overrides_on_the_command_line(tmp_path, capsys):
    assert main(["model-info", "--no-macs", "--json", "--set", "points.k=8", "--set", "volume.size=[50,4,50]"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["config"]["points"]["k"] == 8 and info["volume"]["shape_xyz"] == [50, 4, 50]
    assert main(["model-info", "--no-macs", "--set", "points.k=many"]) == 2  # a bad value names its field
    assert "points.k" in capsys.readouterr().err
    # train refuses a bad --set or --config before it writes anything
    assert main(["train", "--out", str(tmp_path / "run"), "--set", "implicit.steps=abc"]) == 2
    assert "implicit.steps" in capsys.readouterr().err
    (tmp_path / "c.json").write_text(json.dumps({"model": {"points": {"nope": 1}}}))
    assert main(["train", "--out", str(tmp_path / "run"), "--config", str(tmp_path / "c.json")]) == 2
    assert "unknown config field" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
